<!-- Ordered packing (docs/mujoco-packing.md): a tabletop, an x/y/z gantry with a
     two-finger gripper, four free objects and an open box. Positions of the objects and
     the box are set per episode by the C++ side (PackingEnv::Reset); the values below are
     placeholders. Units: metres, kilograms, seconds. -->
<mujoco model="traceflow_packing">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" gravity="0 0 -9.81" integrator="Euler" cone="pyramidal"/>
  <size nconmax="200" njmax="600"/>
  <default>
    <geom friction="1.0 0.005 0.0001" solref="0.01 1" solimp="0.95 0.99 0.001"/>
    <default class="wall">
      <geom type="box" rgba="0.55 0.40 0.25 1" contype="1" conaffinity="1"/>
    </default>
  </default>

  <contact>
    <exclude body1="finger_l" body2="finger_r"/>
  </contact>

  <worldbody>
    <geom name="table" type="plane" size="0.5 0.5 0.01" rgba="0.8 0.8 0.8 1"/>

    <!-- The box: inner half extent 0.09 x 0.09, floor 0.01 thick, walls up to z = 0.06. -->
    <body name="box" pos="0 0.22 0">
      <geom name="box_floor" class="wall" pos="0 0 0.005" size="0.1 0.1 0.005"/>
      <geom name="box_wall_px" class="wall" pos="0.095 0 0.035" size="0.005 0.1 0.025"/>
      <geom name="box_wall_nx" class="wall" pos="-0.095 0 0.035" size="0.005 0.1 0.025"/>
      <geom name="box_wall_py" class="wall" pos="0 0.095 0.035" size="0.09 0.005 0.025"/>
      <geom name="box_wall_ny" class="wall" pos="0 -0.095 0.035" size="0.09 0.005 0.025"/>
    </body>

    <!-- Gantry: slide x, then y, then z; the hand's frame origin is the fingertip centre. -->
    <body name="gantry_x" pos="0 0 0">
      <joint name="gx" type="slide" axis="1 0 0" range="-0.36 0.36" damping="80" armature="0.01"/>
      <inertial pos="0 0 0.3" mass="0.2" diaginertia="0.001 0.001 0.001"/>
      <body name="gantry_y" pos="0 0 0">
        <joint name="gy" type="slide" axis="0 1 0" range="-0.36 0.36" damping="80" armature="0.01"/>
        <inertial pos="0 0 0.3" mass="0.1" diaginertia="0.001 0.001 0.001"/>
        <body name="hand" pos="0 0 0">
          <joint name="gz" type="slide" axis="0 0 1" range="0.015 0.25" damping="80" armature="0.01"/>
          <inertial pos="0 0 0.04" mass="0.3" diaginertia="0.001 0.001 0.001"/>
          <geom name="palm" type="box" pos="0 0 0.03" size="0.015 0.06 0.008" rgba="0.2 0.2 0.2 1"
                contype="0" conaffinity="0"/>
          <body name="finger_l" pos="0 0 0">
            <joint name="fl" type="slide" axis="0 1 0" range="0 0.05" damping="2" armature="0.001"/>
            <geom name="finger_l" type="box" pos="0 0.005 0" size="0.012 0.005 0.02" mass="0.03"
                  rgba="0.1 0.4 0.8 1" condim="4" friction="1.5 0.02 0.0001"/>
          </body>
          <body name="finger_r" pos="0 0 0">
            <joint name="fr" type="slide" axis="0 -1 0" range="0 0.05" damping="2" armature="0.001"/>
            <geom name="finger_r" type="box" pos="0 -0.005 0" size="0.012 0.005 0.02" mass="0.03"
                  rgba="0.1 0.4 0.8 1" condim="4" friction="1.5 0.02 0.0001"/>
          </body>
        </body>
      </body>
    </body>

    <!-- The four objects, identity index k = body order: cube, cylinder, ball, prism. -->
    <body name="obj0_cube" pos="-0.15 -0.1 0.02">
      <freejoint name="obj0"/>
      <geom name="obj0" type="box" size="0.02 0.02 0.02" mass="0.08" rgba="0.9 0.2 0.2 1"/>
    </body>
    <body name="obj1_cylinder" pos="-0.05 -0.1 0.025">
      <freejoint name="obj1"/>
      <geom name="obj1" type="cylinder" size="0.018 0.025" mass="0.06" rgba="0.2 0.8 0.2 1" condim="6"
            friction="1.0 0.005 0.002"/>
    </body>
    <body name="obj2_ball" pos="0.05 -0.1 0.021">
      <freejoint name="obj2"/>
      <geom name="obj2" type="sphere" size="0.021" mass="0.05" rgba="0.9 0.8 0.1 1" condim="6"
            friction="1.0 0.005 0.002"/>
    </body>
    <body name="obj3_prism" pos="0.15 -0.1 0.035">
      <freejoint name="obj3"/>
      <geom name="obj3" type="box" size="0.015 0.015 0.035" mass="0.06" rgba="0.6 0.2 0.8 1"/>
    </body>
  </worldbody>

  <actuator>
    <position name="ax" joint="gx" kp="3000" ctrlrange="-0.36 0.36" forcerange="-60 60"/>
    <position name="ay" joint="gy" kp="3000" ctrlrange="-0.36 0.36" forcerange="-60 60"/>
    <position name="az" joint="gz" kp="3000" ctrlrange="0.015 0.25" forcerange="-60 60"/>
    <position name="afl" joint="fl" kp="150" ctrlrange="0 0.05" forcerange="-8 8"/>
    <position name="afr" joint="fr" kp="150" ctrlrange="0 0.05" forcerange="-8 8"/>
  </actuator>
</mujoco>
