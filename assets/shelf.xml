<mujoco model="msmem_shelf">
  <compiler angle="radian"/>

  <option timestep="0.004" iterations="10" ls_iterations="8">
    <flag eulerdamp="disable" island="disable"/>
  </option>

  <size njmax="184" nconmax="28"/>

  <asset>
    <material name="dummy"/>
  </asset>

  <worldbody>
    <geom name="shelf_floor" size="0.41 0.21 0.01" pos="0 0.21 -0.01" type="box" friction="0.5" rgba="0.8 0.75 0.65 1" material="dummy"/>
    <geom name="shelf_ceiling" size="0.41 0.21 0.01" pos="0 0.21 0.265" type="box" friction="0.5" rgba="0.8 0.75 0.65 1" material="dummy"/>
    <geom name="shelf_left" size="0.01 0.21 0.1275" pos="-0.4 0.21 0.1275" type="box" friction="0.5" rgba="0.8 0.75 0.65 1" material="dummy"/>
    <geom name="shelf_right" size="0.01 0.21 0.1275" pos="0.4 0.21 0.1275" type="box" friction="0.5" rgba="0.8 0.75 0.65 1" material="dummy"/>
    <geom name="shelf_back" size="0.39 0.01 0.1275" pos="0 0.41 0.1275" type="box" friction="0.5" rgba="0.8 0.75 0.65 1" material="dummy"/>
  </worldbody>

  <custom>
    <numeric name="max_contact_points" size="1" data="28"/>
    <numeric name="max_geom_pairs" size="1" data="18"/>
  </custom>
</mujoco>
