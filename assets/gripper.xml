<mujoco model="msmem_gripper">
  <compiler angle="radian"/>

  <option timestep="0.004" iterations="10" ls_iterations="8">
    <flag eulerdamp="disable" island="disable"/>
  </option>

  <asset>
    <material name="dummy"/>
  </asset>

  <worldbody>
    <body name="gripper_target" pos="0 -0.169 0.1275" quat="0.707107 -0.707107 0 0" mocap="true"/>
    <body name="gripper" pos="0 -0.169 0.1275" quat="0.707107 -0.707107 0 0" gravcomp="1">
      <joint name="gripper" type="free"/>
      <geom name="palm" size="0.0625 0.0325 0.04" pos="0 0 -0.109" type="box" contype="2" conaffinity="2" rgba="0.2 0.2 0.2 1" mass="0.5"/>
      <geom name="wrist" size="0.0375 0.045" pos="0 0 -0.194" type="capsule" contype="2" conaffinity="2" rgba="0.5 0.5 0.55 1" mass="0.5"/>
      <body name="finger_left" gravcomp="1">
        <joint name="finger_left" type="slide" range="0 0.0425" armature="0.05" damping="22" axis="-1 0 0"/>
        <geom name="pad_left" size="0.004 0.011 0.019" pos="-0.004 0 0" type="box" contype="2" conaffinity="2" condim="4" friction="1 0.02" rgba="0.1 0.1 0.1 1" mass="0.025"/>
        <geom name="link_left" size="0.007 0.0135 0.025" pos="-0.007 0 -0.044" type="box" contype="2" conaffinity="2" rgba="0.1 0.1 0.1 1" mass="0.025"/>
      </body>
      <body name="finger_right" gravcomp="1">
        <joint name="finger_right" type="slide" range="0 0.0425" armature="0.05" damping="22" axis="1 0 0"/>
        <geom name="pad_right" size="0.004 0.011 0.019" pos="0.004 0 0" type="box" contype="2" conaffinity="2" condim="4" friction="1 0.02" rgba="0.1 0.1 0.1 1" mass="0.025"/>
        <geom name="link_right" size="0.007 0.0135 0.025" pos="0.007 0 -0.044" type="box" contype="2" conaffinity="2" rgba="0.1 0.1 0.1 1" mass="0.025"/>
      </body>
    </body>
    <body name="forearm" pos="0 -0.408 0.1275" mocap="true">
      <geom name="forearm" size="0.045 0.2" pos="0 -0.2 0" quat="0.707107 -0.707107 0 0" type="capsule" contype="2" conaffinity="2" rgba="0.6 0.6 0.65 1" mass="1"/>
    </body>
  </worldbody>

  <contact>
    <exclude body1="finger_left" body2="finger_right"/>
    <exclude body1="gripper" body2="forearm"/>
    <exclude body1="finger_left" body2="forearm"/>
    <exclude body1="finger_right" body2="forearm"/>
  </contact>

  <equality>
    <weld name="gripper_drive" body1="gripper" body2="gripper_target" relpose="0 0 0 1 0 0 0" solref="0.01"/>
    <joint joint1="finger_right" joint2="finger_left" solref="0.01"/>
  </equality>

  <actuator>
    <general name="grip" joint="finger_left" ctrlrange="0 0.085" forcerange="-60 60" gear="2" input="pos" biastype="affine" gainprm="1500" biasprm="0 -1500"/>
  </actuator>
</mujoco>
