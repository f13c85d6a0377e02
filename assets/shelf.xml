<mujoco model="msmem_shelf">
  <compiler angle="radian" autolimits="true" />
  <option timestep="0.004" integrator="Euler" solver="Newton" iterations="10" ls_iterations="8" cone="pyramidal" impratio="1" noslip_iterations="0">
    <flag eulerdamp="disable" island="disable" />
  </option>
  <size nconmax="28" njmax="184" />
  <custom>
    <numeric name="max_contact_points" data="28" />
    <numeric name="max_geom_pairs" data="18" />
  </custom>
  <asset>
    <material name="dummy" />
  </asset>
  <worldbody>
    <geom name="shelf_floor" type="box" pos="0 0.21 -0.01" size="0.41 0.21 0.01" friction="0.5" contype="1" conaffinity="1" rgba="0.8 0.75 0.65 1" material="dummy" />
    <geom name="shelf_ceiling" type="box" pos="0 0.21 0.265" size="0.41 0.21 0.01" friction="0.5" contype="1" conaffinity="1" rgba="0.8 0.75 0.65 1" material="dummy" />
    <geom name="shelf_left" type="box" pos="-0.4 0.21 0.1275" size="0.01 0.21 0.1275" friction="0.5" contype="1" conaffinity="1" rgba="0.8 0.75 0.65 1" material="dummy" />
    <geom name="shelf_right" type="box" pos="0.4 0.21 0.1275" size="0.01 0.21 0.1275" friction="0.5" contype="1" conaffinity="1" rgba="0.8 0.75 0.65 1" material="dummy" />
    <geom name="shelf_back" type="box" pos="0 0.41 0.1275" size="0.39 0.01 0.1275" friction="0.5" contype="1" conaffinity="1" rgba="0.8 0.75 0.65 1" material="dummy" />
  </worldbody>
</mujoco>
