<mujoco model="msmem_shelf">
  <compiler angle="radian" autolimits="true" />
  <option timestep="0.004" integrator="Euler" solver="Newton" iterations="10" ls_iterations="8" cone="pyramidal" impratio="1" noslip_iterations="0">
    <flag eulerdamp="disable" island="disable" />
  </option>
  <size nconmax="88" njmax="544" />
  <custom>
    <numeric name="max_contact_points" data="88" />
    <numeric name="max_geom_pairs" data="48" />
  </custom>
  <asset>
    <material name="dummy" />
    <mesh name="mesh_tomato_soup_can" vertex="0.0329999998 0 -0.0505000018 0.0313848667 0.0101975612 -0.0505000018 0.0266975611 0.0193969142 -0.0505000018 0.0193969142 0.0266975611 -0.0505000018 0.0101975612 0.0313848667 -0.0505000018 2.0206672e-18 0.0329999998 -0.0505000018 -0.0101975612 0.0313848667 -0.0505000018 -0.0193969142 0.0266975611 -0.0505000018 -0.0266975611 0.0193969142 -0.0505000018 -0.0313848667 0.0101975612 -0.0505000018 -0.0329999998 4.0413344e-18 -0.0505000018 -0.0313848667 -0.0101975612 -0.0505000018 -0.0266975611 -0.0193969142 -0.0505000018 -0.0193969142 -0.0266975611 -0.0505000018 -0.0101975612 -0.0313848667 -0.0505000018 -6.0620018e-18 -0.0329999998 -0.0505000018 0.0101975612 -0.0313848667 -0.0505000018 0.0193969142 -0.0266975611 -0.0505000018 0.0266975611 -0.0193969142 -0.0505000018 0.0313848667 -0.0101975612 -0.0505000018 0.0329999998 0 0.0505000018 0.0313848667 0.0101975612 0.0505000018 0.0266975611 0.0193969142 0.0505000018 0.0193969142 0.0266975611 0.0505000018 0.0101975612 0.0313848667 0.0505000018 2.0206672e-18 0.0329999998 0.0505000018 -0.0101975612 0.0313848667 0.0505000018 -0.0193969142 0.0266975611 0.0505000018 -0.0266975611 0.0193969142 0.0505000018 -0.0313848667 0.0101975612 0.0505000018 -0.0329999998 4.0413344e-18 0.0505000018 -0.0313848667 -0.0101975612 0.0505000018 -0.0266975611 -0.0193969142 0.0505000018 -0.0193969142 -0.0266975611 0.0505000018 -0.0101975612 -0.0313848667 0.0505000018 -6.0620018e-18 -0.0329999998 0.0505000018 0.0101975612 -0.0313848667 0.0505000018 0.0193969142 -0.0266975611 0.0505000018 0.0266975611 -0.0193969142 0.0505000018 0.0313848667 -0.0101975612 0.0505000018" />
    <mesh name="mesh_mustard_bottle" vertex="0.0250000004 0 -0.0874999985 0.0216506347 0.0212500002 -0.0874999985 0.0125000002 0.0368060805 -0.0874999985 1.53080846e-18 0.0425000004 -0.0874999985 -0.0125000002 0.0368060805 -0.0874999985 -0.0216506347 0.0212500002 -0.0874999985 -0.0250000004 5.20474904e-18 -0.0874999985 -0.0216506347 -0.0212500002 -0.0874999985 -0.0125000002 -0.0368060805 -0.0874999985 -4.5924257e-18 -0.0425000004 -0.0874999985 0.0125000002 -0.0368060805 -0.0874999985 0.0216506347 -0.0212500002 -0.0874999985 0.0250000004 0 0.0350000001 0.0216506347 0.0212500002 0.0350000001 0.0125000002 0.0368060805 0.0350000001 1.53080846e-18 0.0425000004 0.0350000001 -0.0125000002 0.0368060805 0.0350000001 -0.0216506347 0.0212500002 0.0350000001 -0.0250000004 5.20474904e-18 0.0350000001 -0.0216506347 -0.0212500002 0.0350000001 -0.0125000002 -0.0368060805 0.0350000001 -4.5924257e-18 -0.0425000004 0.0350000001 0.0125000002 -0.0368060805 0.0350000001 0.0216506347 -0.0212500002 0.0350000001 0.00749999983 0 0.0874999985 0.00649519032 0.00743750017 0.0874999985 0.00374999992 0.0128821274 0.0874999985 4.59242559e-19 0.0148750003 0.0874999985 -0.00374999992 0.0128821274 0.0874999985 -0.00649519032 0.00743750017 0.0874999985 -0.00749999983 1.82166202e-18 0.0874999985 -0.00649519032 -0.00743750017 0.0874999985 -0.00374999992 -0.0128821274 0.0874999985 -1.37772763e-18 -0.0148750003 0.0874999985 0.00374999992 -0.0128821274 0.0874999985 0.00649519032 -0.00743750017 0.0874999985" />
  </asset>
  <worldbody>
    <geom name="shelf_floor" type="box" pos="0 0.21 -0.01" size="0.41 0.21 0.01" friction="0.5" contype="1" conaffinity="1" rgba="0.8 0.75 0.65 1" material="dummy" />
    <geom name="shelf_ceiling" type="box" pos="0 0.21 0.265" size="0.41 0.21 0.01" friction="0.5" contype="1" conaffinity="1" rgba="0.8 0.75 0.65 1" material="dummy" />
    <geom name="shelf_left" type="box" pos="-0.4 0.21 0.1275" size="0.01 0.21 0.1275" friction="0.5" contype="1" conaffinity="1" rgba="0.8 0.75 0.65 1" material="dummy" />
    <geom name="shelf_right" type="box" pos="0.4 0.21 0.1275" size="0.01 0.21 0.1275" friction="0.5" contype="1" conaffinity="1" rgba="0.8 0.75 0.65 1" material="dummy" />
    <geom name="shelf_back" type="box" pos="0 0.41 0.1275" size="0.39 0.01 0.1275" friction="0.5" contype="1" conaffinity="1" rgba="0.8 0.75 0.65 1" material="dummy" />
    <body name="obj0" pos="-0.209999993 0.129999995 0.0874999985" quat="0.988771081 0 0 0.149438128">
      <freejoint name="obj0" />
      <geom type="box" size="0.0189999994 0.0445000008 0.0874999985" name="obj0" mass="0.514" friction="0.5 0.005 0.0001" rgba="0.95 0.85 0.3 1" contype="3" conaffinity="3" condim="3" material="dummy" />
      <geom name="obj0_midphase" type="sphere" size="0.001" mass="0" contype="0" conaffinity="0" group="5" rgba="0 0 0 0" />
    </body>
    <body name="obj1" pos="0.0500000007 0.200000003 0.0505000018" quat="0.852524519 0 0 -0.522687256">
      <freejoint name="obj1" />
      <geom type="mesh" mesh="mesh_tomato_soup_can" name="obj1" mass="0.349" friction="0.5 0.005 0.0001" rgba="0.8 0.1 0.1 1" contype="3" conaffinity="3" condim="3" material="dummy" />
      <geom name="obj1_midphase" type="sphere" size="0.001" mass="0" contype="0" conaffinity="0" group="5" rgba="0 0 0 0" />
    </body>
    <body name="obj3" pos="0.170000002 0.310000002 0.0874999985" quat="0.540302277 0 0 0.841470957">
      <freejoint name="obj3" />
      <geom type="mesh" mesh="mesh_mustard_bottle" name="obj3" mass="0.603" friction="0.5 0.005 0.0001" rgba="0.95 0.85 0.05 1" contype="3" conaffinity="3" condim="3" material="dummy" />
      <geom name="obj3_midphase" type="sphere" size="0.001" mass="0" contype="0" conaffinity="0" group="5" rgba="0 0 0 0" />
    </body>
    <body name="obj4" pos="-0.0299999993 0.330000013 0.104999997" quat="0.939311504 0.0097968746 -0.0048984373 0.34289059">
      <freejoint name="obj4" />
      <geom type="box" size="0.0299999993 0.0790000036 0.104999997" name="obj4" mass="0.411" friction="0.5 0.005 0.0001" rgba="0.85 0.2 0.15 1" contype="3" conaffinity="3" condim="3" material="dummy" />
      <geom name="obj4_midphase" type="sphere" size="0.001" mass="0" contype="0" conaffinity="0" group="5" rgba="0 0 0 0" />
    </body>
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
