<!-- vfp/Avoiding-v0: D3IL-style obstacle avoidance (units: metres).
     A rod end-effector slides in the x-y plane, driven by two position actuators that track the
     desired xy; six fixed cylinders block the way to the finish line y > 0.35.
     Only rod <-> obstacle contacts are enabled (contype/conaffinity bits), so any contact the
     solver reports is a collision with an obstacle. -->
<mujoco model="vfp_avoiding">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" gravity="0 0 0"/>
  <visual>
    <global offwidth="640" offheight="640"/>
    <quality shadowsize="0"/>
  </visual>
  <default>
    <geom contype="0" conaffinity="0" friction="0.4 0.005 0.0001"/>
    <default class="obstacle">
      <geom type="cylinder" size="0.025 0.04" rgba="0.85 0.2 0.2 1" contype="2" conaffinity="1"/>
    </default>
  </default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.93 0.93 0.93" rgb2="0.86 0.86 0.86"
             width="256" height="256"/>
    <material name="table" texture="grid" texrepeat="8 8"/>
  </asset>
  <worldbody>
    <light pos="0.5 0.0 3.0" dir="0 0 -1" directional="true" castshadow="false"/>
    <camera name="top" pos="0.525 0.05 4.0" xyaxes="1 0 0 0 1 0" fovy="11"/>
    <geom name="table" type="plane" pos="0.5 0.05 0" size="0.45 0.45 0.01" material="table"/>
    <geom name="finish_line" type="box" pos="0.5 0.35 0.0005" size="0.35 0.003 0.0005"
          rgba="0.1 0.6 0.1 1"/>
    <geom name="start_marker" type="cylinder" pos="0.525 -0.28 0.0005" size="0.015 0.0005"
          rgba="0.2 0.2 0.8 0.5"/>
    <geom name="obstacle_1" class="obstacle" pos="0.5 -0.1 0.04" size="0.03 0.04"/>
    <geom name="obstacle_2" class="obstacle" pos="0.425 0.08 0.04"/>
    <geom name="obstacle_3" class="obstacle" pos="0.575 0.08 0.04"/>
    <geom name="obstacle_4" class="obstacle" pos="0.35 0.26 0.04"/>
    <geom name="obstacle_5" class="obstacle" pos="0.5 0.26 0.04"/>
    <geom name="obstacle_6" class="obstacle" pos="0.65 0.26 0.04"/>
    <!-- Desired position marker: a mocap body with no collisions, moved only when rendering. -->
    <body name="desired" mocap="true" pos="0.525 -0.28 0.001">
      <geom type="cylinder" size="0.006 0.001" rgba="1 0.6 0 0.8"/>
    </body>
    <body name="rod" pos="0 0 0.05">
      <joint name="rod_x" type="slide" axis="1 0 0" damping="0"/>
      <joint name="rod_y" type="slide" axis="0 1 0" damping="0"/>
      <geom name="rod" type="cylinder" size="0.01 0.04" mass="0.05" rgba="0.1 0.3 0.9 1"
            contype="1" conaffinity="2"/>
    </body>
  </worldbody>
  <actuator>
    <position name="act_x" joint="rod_x" kp="2000" kv="20" ctrlrange="0 1"/>
    <position name="act_y" joint="rod_y" kp="2000" kv="20" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
