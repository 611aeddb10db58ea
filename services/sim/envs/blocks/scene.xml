<!-- The blocks task: a table with four slots (slot 3, the pad, at the table's right edge),
     three 4 cm blocks, and a gripper: a mocap target welded to a free hand with two
     position-actuated sliding fingers. Physics at a 2 ms step. -->
<mujoco model="amps_blocks">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" gravity="0 0 -9.81" cone="elliptic" impratio="10" integrator="implicitfast"/>
  <size memory="4M"/>

  <visual>
    <global offwidth="640" offheight="480" azimuth="-90" elevation="-35"/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5"/>
  </visual>

  <default>
    <geom solref="0.004 1" solimp="0.95 0.99 0.001" friction="1 0.005 0.0001"/>
    <default class="marker">
      <geom type="box" contype="0" conaffinity="0" group="1"/>
    </default>
    <default class="block">
      <geom type="box" size="0.02 0.02 0.02" mass="0.05" condim="4" friction="0.5 0.005 0.0001"/>
    </default>
    <default class="finger">
      <geom type="box" size="0.012 0.006 0.015" mass="0.05" condim="4" friction="1.5 0.01 0.001"
            rgba="0.25 0.25 0.28 1"/>
      <joint type="slide" range="0 0.045" damping="4" armature="0.001"/>
    </default>
  </default>

  <worldbody>
    <light name="top" pos="0 -0.4 1.2" dir="0 0.35 -1" directional="true" castshadow="false"/>
    <camera name="front" pos="-0.01 -0.45 0.33" xyaxes="1 0 0 0 0.5 0.866" fovy="45"/>
    <geom name="floor" type="plane" pos="0 0 -0.4" size="1 1 0.05" rgba="0.82 0.82 0.8 1"/>

    <!-- Table top surface at z = 0; its right edge at x = 0.17, flush with a block centred on the pad. -->
    <body name="table">
      <geom name="table_top" type="box" pos="-0.065 0 -0.02" size="0.235 0.15 0.02"
            friction="0.5 0.005 0.0001" rgba="0.62 0.47 0.33 1"/>
      <geom type="box" pos="-0.27 -0.12 -0.21" size="0.015 0.015 0.19" rgba="0.45 0.33 0.22 1"/>
      <geom type="box" pos="-0.27 0.12 -0.21" size="0.015 0.015 0.19" rgba="0.45 0.33 0.22 1"/>
      <geom type="box" pos="0.13 -0.12 -0.21" size="0.015 0.015 0.19" rgba="0.45 0.33 0.22 1"/>
      <geom type="box" pos="0.13 0.12 -0.21" size="0.015 0.015 0.19" rgba="0.45 0.33 0.22 1"/>
      <geom class="marker" pos="-0.15 0 0.0005" size="0.03 0.03 0.0005" rgba="0.9 0.9 0.85 1"/>
      <geom class="marker" pos="-0.05 0 0.0005" size="0.03 0.03 0.0005" rgba="0.9 0.9 0.85 1"/>
      <geom class="marker" pos="0.05 0 0.0005" size="0.03 0.03 0.0005" rgba="0.9 0.9 0.85 1"/>
      <geom class="marker" pos="0.15 0 0.0005" size="0.03 0.03 0.0005" rgba="0.95 0.8 0.2 1"/>
    </body>

    <body name="red" pos="-0.15 0 0.02">
      <freejoint name="red"/>
      <geom name="red" class="block" rgba="0.85 0.15 0.15 1"/>
    </body>
    <body name="green" pos="-0.05 0 0.02">
      <freejoint name="green"/>
      <geom name="green" class="block" rgba="0.15 0.7 0.2 1"/>
    </body>
    <body name="blue" pos="0.05 0 0.02">
      <freejoint name="blue"/>
      <geom name="blue" class="block" rgba="0.15 0.3 0.85 1"/>
    </body>

    <body name="hand_target" mocap="true" pos="0 0 0.2"/>
    <body name="hand" pos="0 0 0.2" gravcomp="1">
      <freejoint name="hand"/>
      <geom name="palm" type="box" pos="0 0 0.03" size="0.015 0.05 0.012" mass="0.3"
            contype="0" conaffinity="0" rgba="0.35 0.35 0.4 1"/>
      <body name="finger_left" gravcomp="1">
        <joint name="finger_left" class="finger" axis="0 1 0"/>
        <geom name="finger_left" class="finger" pos="0 0.006 0"/>
      </body>
      <body name="finger_right" gravcomp="1">
        <joint name="finger_right" class="finger" axis="0 -1 0"/>
        <geom name="finger_right" class="finger" pos="0 -0.006 0"/>
      </body>
    </body>
  </worldbody>

  <equality>
    <weld name="hand_to_target" body1="hand" body2="hand_target" solref="0.005 1"/>
  </equality>

  <contact>
    <exclude body1="finger_left" body2="finger_right"/>
  </contact>

  <actuator>
    <position name="finger_left" joint="finger_left" kp="400" ctrlrange="0 0.045" forcerange="-12 12"/>
    <position name="finger_right" joint="finger_right" kp="400" ctrlrange="0 0.045" forcerange="-12 12"/>
  </actuator>
</mujoco>
