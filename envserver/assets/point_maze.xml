<!--
point_maze: a point in the square [-1, 1]^2 with two inner walls that make an
S-shaped, deceptive path (the goal is straight above the start, behind both
walls).

  - The point: a sphere of radius 0.02 on two slide joints (x, y), no gravity.
    Velocity actuators (kv = 10, ctrl in [-1, 1] m/s) make the point track the
    commanded velocity; one env step is frame_skip = 10 physics steps of
    0.01 s, so a full action moves it about 0.1 per env step.
  - Outer walls: boxes just outside x = +-1 and y = +-1.
  - Lower wall: y = -0.25, from x = -1 to x = 0.5 (gap on the right).
  - Upper wall: y = +0.25, from x = -0.5 to x = 1 (gap on the left).
  - Start: (-0.5, -0.75) plus uniform reset noise of +-0.05 on each axis.
  - Goal: (-0.5, 0.8), the site "goal"; reached within 0.05.
-->
<mujoco model="point_maze">
  <compiler angle="radian"/>
  <option timestep="0.01" gravity="0 0 0" integrator="implicitfast"/>
  <default>
    <geom contype="1" conaffinity="1" friction="0 0 0" solref="0.005 1"/>
  </default>
  <worldbody>
    <geom name="floor" type="plane" pos="0 0 -0.1" size="1.2 1.2 0.1" contype="0" conaffinity="0" rgba="0.9 0.9 0.9 1"/>
    <geom name="wall_left" type="box" pos="-1.05 0 0" size="0.05 1.1 0.1" rgba="0.3 0.3 0.3 1"/>
    <geom name="wall_right" type="box" pos="1.05 0 0" size="0.05 1.1 0.1" rgba="0.3 0.3 0.3 1"/>
    <geom name="wall_bottom" type="box" pos="0 -1.05 0" size="1.1 0.05 0.1" rgba="0.3 0.3 0.3 1"/>
    <geom name="wall_top" type="box" pos="0 1.05 0" size="1.1 0.05 0.1" rgba="0.3 0.3 0.3 1"/>
    <geom name="wall_lower" type="box" pos="-0.25 -0.25 0" size="0.75 0.01 0.1" rgba="0.3 0.3 0.3 1"/>
    <geom name="wall_upper" type="box" pos="0.25 0.25 0" size="0.75 0.01 0.1" rgba="0.3 0.3 0.3 1"/>
    <site name="goal" pos="-0.5 0.8 0" size="0.05" rgba="0 0.8 0 0.5"/>
    <body name="point" pos="0 0 0">
      <joint name="x" type="slide" axis="1 0 0" ref="0" damping="0"/>
      <joint name="y" type="slide" axis="0 1 0" ref="0" damping="0"/>
      <geom name="point_geom" type="sphere" size="0.02" mass="1" rgba="0.8 0.2 0.2 1"/>
    </body>
  </worldbody>
  <keyframe>
    <key name="start" qpos="-0.5 -0.75"/>
  </keyframe>
  <actuator>
    <velocity name="vx" joint="x" kv="10" ctrllimited="true" ctrlrange="-1 1"/>
    <velocity name="vy" joint="y" kv="10" ctrllimited="true" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
