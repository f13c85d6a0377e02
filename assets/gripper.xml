<mujoco model="msmem_gripper">
  <compiler angle="radian" autolimits="true" />
  <option timestep="0.004" integrator="Euler" solver="Newton" iterations="10" ls_iterations="8" cone="pyramidal" impratio="1" noslip_iterations="0">
    <flag eulerdamp="disable" island="disable" />
  </option>
  <asset>
    <material name="dummy" />
  </asset>
  <worldbody>
    <body name="gripper_target" mocap="true" pos="0 -0.169 0.1275" quat="0.707106781 -0.707106781 0 0" />
    <body name="gripper" pos="0 -0.169 0.1275" quat="0.707106781 -0.707106781 0 0" gravcomp="1">
      <freejoint name="gripper" />
      <geom name="palm" type="box" pos="0 0 -0.109" size="0.0625 0.0325 0.04" rgba="0.2 0.2 0.2 1" mass="0.5" contype="2" conaffinity="2" />
      <geom name="wrist" type="capsule" fromto="0 0 -0.149 0 0 -0.239" size="0.0375" rgba="0.5 0.5 0.55 1" mass="0.5" contype="2" conaffinity="2" />
      <body name="finger_left" gravcomp="1">
        <joint name="finger_left" type="slide" axis="-1 0 0" range="0 0.0425" damping="22" armature="0.05" />
        <geom name="pad_left" type="box" pos="-0.004 0 0" size="0.004 0.011 0.019" mass="0.025" rgba="0.1 0.1 0.1 1" contype="2" conaffinity="2" friction="1 0.02 0.0001" condim="4" />
        <geom name="link_left" type="box" pos="-0.007 0 -0.044" size="0.007 0.0135 0.025" mass="0.025" rgba="0.1 0.1 0.1 1" contype="2" conaffinity="2" />
      </body>
      <body name="finger_right" gravcomp="1">
        <joint name="finger_right" type="slide" axis="1 0 0" range="0 0.0425" damping="22" armature="0.05" />
        <geom name="pad_right" type="box" pos="0.004 0 0" size="0.004 0.011 0.019" mass="0.025" rgba="0.1 0.1 0.1 1" contype="2" conaffinity="2" friction="1 0.02 0.0001" condim="4" />
        <geom name="link_right" type="box" pos="0.007 0 -0.044" size="0.007 0.0135 0.025" mass="0.025" rgba="0.1 0.1 0.1 1" contype="2" conaffinity="2" />
      </body>
    </body>
    <body name="forearm" mocap="true" pos="0 -0.408 0.1275">
      <geom name="forearm" type="capsule" fromto="0 0 0 0 -0.4 0" size="0.045" rgba="0.6 0.6 0.65 1" mass="1" contype="2" conaffinity="2" />
    </body>
  </worldbody>
  <contact>
    <exclude body1="finger_left" body2="finger_right" />
    <exclude body1="forearm" body2="gripper" />
    <exclude body1="forearm" body2="finger_left" />
    <exclude body1="forearm" body2="finger_right" />
  </contact>
  <equality>
    <weld name="gripper_drive" body1="gripper" body2="gripper_target" relpose="0 0 0 1 0 0 0" solref="0.01 1" />
    <joint joint1="finger_right" joint2="finger_left" polycoef="0 1 0 0 0" solref="0.01 1" />
  </equality>
  <actuator>
    <position name="grip" joint="finger_left" gear="2" kp="1500" ctrlrange="0 0.085" forcerange="-60 60" />
  </actuator>
</mujoco>
