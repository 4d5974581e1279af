<!-- A point mass on a plane, pushed by two motors: the tiny task of our tests and CI smoke runs.
     No contacts, two slide joints: MJX compiles it in seconds on a CPU. -->
<mujoco model="point_mass">
  <option timestep="0.02" integrator="Euler">
    <flag contact="disable"/>
  </option>
  <default>
    <joint type="slide" damping="0.5" limited="false"/>
    <motor gear="1" ctrlrange="-1 1" ctrllimited="true"/>
  </default>
  <worldbody>
    <body name="mass" pos="0 0 0">
      <joint name="x" axis="1 0 0"/>
      <joint name="y" axis="0 1 0"/>
      <geom name="mass" type="sphere" size="0.05" mass="0.1" rgba="0.9 0.4 0.2 1"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="fx" joint="x"/>
    <motor name="fy" joint="y"/>
  </actuator>
</mujoco>
