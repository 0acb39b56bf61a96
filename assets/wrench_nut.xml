<!--
  Wrench-nut assembly scene for frx (DESIGN.md section 2).
  Geometry here is the largest size variant; frx/sim/wrench_task.py rewrites
  per-environment geom sizes/positions for the other four variants.
  Only primitives MJX collides and ray-casts well: plane and boxes.
  Collisions are explicit <pair>s (every geom has contype=conaffinity=0), so MJX
  computes exactly the contacts the task needs and nothing else.
-->
<mujoco model="wrench_nut">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" integrator="implicitfast" cone="pyramidal" impratio="1"
          iterations="8" ls_iterations="8">
    <flag eulerdamp="disable"/>
  </option>

  <default>
    <geom contype="0" conaffinity="0" friction="1 0.005 0.0001" solref="0.01 1" solimp="0.95 0.99 0.001"/>
    <pair solref="0.01 1" solimp="0.95 0.99 0.001"/>
    <default class="hand_slide">
      <joint type="slide" armature="0.5" damping="40"/>
      <position kp="2000" kv="60" ctrlrange="-1 1" forcerange="-80 80"/>
    </default>
    <default class="hand_hinge">
      <joint type="hinge" armature="0.02" damping="1.0"/>
      <position kp="60" kv="2.5" ctrlrange="-3.2 3.2" forcerange="-8 8"/>
    </default>
    <default class="finger">
      <joint type="slide" axis="0 1 0" range="0 0.03" armature="0.05" damping="100"/>
      <motor gear="-1" ctrlrange="-12 12"/>
    </default>
  </default>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.55 0.5 0.45" rgb2="0.5 0.45 0.4"
             width="64" height="64"/>
    <material name="table" texture="grid" texrepeat="8 8"/>
  </asset>

  <worldbody>
    <light name="sun" pos="0.2 -0.2 1.2" dir="-0.2 0.2 -1" directional="true"/>
    <geom name="table" type="plane" size="0 0 0.05" rgba="0.55 0.5 0.45 1" material="table"/>
    <!-- fovy 46 (was 55), tilted up 1.5 deg, frames the workspace: every reset's holder, bolt and hand start stay
         in view (measured over demo frames), and a pixel at the bolt spans 7.0 mm, not 8.5. -->
    <camera name="third" pos="0.30 -0.25 0.30" fovy="46"
            xyaxes="0.640 0.768 0 -0.4203 0.3500 0.8376"/>

    <!-- Static fixtures are mocap bodies so their poses can be randomized per env in mjx.Data. -->
    <body name="holder" mocap="true" pos="0 -0.1 0">
      <geom name="cradle_a" type="box" pos="-0.045 0 0.015" size="0.008 0.02 0.015" rgba="0.25 0.3 0.6 1"/>
      <geom name="cradle_b" type="box" pos="0.045 0 0.015" size="0.008 0.02 0.015" rgba="0.25 0.3 0.6 1"/>
      <geom name="lip_a" type="box" pos="-0.045 0.0105 0.0335" size="0.008 0.0035 0.0035" rgba="0.25 0.3 0.6 1"/>
      <geom name="lip_b" type="box" pos="-0.045 -0.0105 0.0335" size="0.008 0.0035 0.0035" rgba="0.25 0.3 0.6 1"/>
    </body>

    <!-- The bolt is a plain static body whose position is a per-env model field: MJX does not
         carry mocap poses down to child bodies such as the nut. -->
    <body name="bolt" pos="0 0.1 0">
      <geom name="bolt_post" type="box" pos="0 0 0.015" size="0.006 0.006 0.015" rgba="0.4 0.4 0.42 1"/>
      <!-- Flange under the nut: the jaws bottom out on it instead of sliding down past the nut. -->
      <geom name="flange" type="box" pos="0 0 0.0275" size="0.022 0.022 0.0025" rgba="0.35 0.35 0.37 1"/>
      <geom name="bolt_stub" type="box" pos="0 0 0.044" size="0.004 0.004 0.004" rgba="0.4 0.4 0.42 1"/>
      <body name="nut" pos="0 0 0.03">
        <joint name="nut_hinge" type="hinge" axis="0 0 1" frictionloss="0.25" damping="0.02" armature="0.002"/>
        <inertial pos="0 0 0.005" mass="0.02" diaginertia="2e-6 2e-6 2e-6"/>
        <!-- A regular hexagonal prism is exactly three boxes rotated 0/60/120 deg. -->
        <geom name="nut_0" type="box" pos="0 0 0.005" size="0.006928 0.012 0.005" euler="0 0 0" rgba="0.8 0.65 0.2 1"/>
        <geom name="nut_1" type="box" pos="0 0 0.005" size="0.006928 0.012 0.005" euler="0 0 1.0471976" rgba="0.8 0.65 0.2 1"/>
        <geom name="nut_2" type="box" pos="0 0 0.005" size="0.006928 0.012 0.005" euler="0 0 2.0943951" rgba="0.8 0.65 0.2 1"/>
        <!-- Chamfer proxy: the top of the nut is a narrower hexagon (sizes set per variant in
             WrenchTask._variant_geometry). It spins freely inside the slot, so only jaws that reach
             the full-width flats below it can turn the nut: shallow insertion fails physically. -->
        <geom name="nut_t0" type="box" pos="0 0 0.0085" size="0.006 0.01 0.0015" euler="0 0 0" rgba="0.8 0.65 0.2 1"/>
        <geom name="nut_t1" type="box" pos="0 0 0.0085" size="0.006 0.01 0.0015" euler="0 0 1.0471976" rgba="0.8 0.65 0.2 1"/>
        <geom name="nut_t2" type="box" pos="0 0 0.0085" size="0.006 0.01 0.0015" euler="0 0 2.0943951" rgba="0.8 0.65 0.2 1"/>
      </body>
    </body>

    <!-- Wrench: body origin is the centre of the open-end slot; the handle runs along -x. -->
    <body name="wrench" pos="0.09 -0.1 0.033">
      <freejoint name="wrench_free"/>
      <geom name="handle" type="box" pos="-0.09 0 0" size="0.07 0.006 0.003" mass="0.09" rgba="0.7 0.72 0.75 1"/>
      <geom name="jaw_l" type="box" mass="0.01" pos="0.0015 0.0159 0" size="0.0154 0.0035 0.004" rgba="0.72 0.74 0.78 1"/>
      <geom name="jaw_r" type="box" mass="0.01" pos="0.0015 -0.0159 0" size="0.0154 0.0035 0.004" rgba="0.72 0.74 0.78 1"/>
      <geom name="jaw_back" type="box" mass="0.01" pos="-0.0175 0 0" size="0.0035 0.0194 0.004" rgba="0.72 0.74 0.78 1"/>
    </body>

    <!-- Floating parallel-jaw hand: 3 slides + yaw/pitch/roll hinges, position-servoed.
         Body origin of "palm" is the tool centre point between the finger pads. -->
    <body name="hand_x" pos="0 0 0" gravcomp="1">
      <joint name="hand_x" class="hand_slide" axis="1 0 0" range="-0.5 0.5"/>
      <inertial pos="0 0 0" mass="0.05" diaginertia="1e-4 1e-4 1e-4"/>
      <body name="hand_y" gravcomp="1">
        <joint name="hand_y" class="hand_slide" axis="0 1 0" range="-0.5 0.5"/>
        <inertial pos="0 0 0" mass="0.05" diaginertia="1e-4 1e-4 1e-4"/>
        <body name="hand_z" gravcomp="1">
          <joint name="hand_z" class="hand_slide" axis="0 0 1" range="-0.02 0.5"/>
          <inertial pos="0 0 0" mass="0.05" diaginertia="1e-4 1e-4 1e-4"/>
          <body name="hand_yaw" gravcomp="1">
            <joint name="hand_yaw" class="hand_hinge" axis="0 0 1" range="-3.14 3.14"/>
            <inertial pos="0 0 0" mass="0.02" diaginertia="1e-4 1e-4 1e-4"/>
            <body name="hand_pitch" gravcomp="1">
              <joint name="hand_pitch" class="hand_hinge" axis="0 1 0" range="-1.2 1.2"/>
              <inertial pos="0 0 0" mass="0.02" diaginertia="1e-4 1e-4 1e-4"/>
              <body name="palm" gravcomp="1">
                <joint name="hand_roll" class="hand_hinge" axis="1 0 0" range="-1.2 1.2"/>
                <inertial pos="0 0 0.05" mass="0.3" diaginertia="4e-4 4e-4 4e-4"/>
                <geom name="palm" type="box" pos="0 0 0.053" size="0.015 0.035 0.008" rgba="0.15 0.15 0.17 1"/>
                <site name="tcp" pos="0 0 0" size="0.002"/>
                <!-- Eye-in-hand camera on a bracket 10 cm above the pads, looking down at the
                     span from the pads to the wrench's open end: the slot and the nut under it
                     are in view (~2.4 mm a pixel at 64 x 64) when INSERT and ROTATE need them.
                     A camera behind the fingers saw the slot only through the 12 mm gap between
                     them, at 3.8 mm a pixel; one ray a pixel means no sub-pixel edges. -->
                <camera name="wrist" pos="0.04 0 0.10" fovy="70" xyaxes="0 -1 0 0.995 0 0.0995"/>
                <body name="finger_l" pos="0 0.004 0" gravcomp="1">
                  <joint name="finger_l" class="finger" axis="0 1 0"/>
                  <inertial pos="0 0 0.02" mass="0.03" diaginertia="1e-5 1e-5 1e-5"/>
                  <geom name="finger_l" type="box" pos="0 0 0.02" size="0.009 0.004 0.025" rgba="0.85 0.3 0.2 1"/>
                  <geom name="tooth_l" type="box" pos="0 -0.0035 -0.0055" size="0.009 0.0035 0.0015" rgba="0.85 0.3 0.2 1"/>
                  <geom name="cap_l" type="box" pos="0 -0.0035 0.0055" size="0.009 0.0035 0.0015" rgba="0.85 0.3 0.2 1"/>
                </body>
                <body name="finger_r" pos="0 -0.004 0" gravcomp="1">
                  <joint name="finger_r" class="finger" axis="0 -1 0"/>
                  <inertial pos="0 0 0.02" mass="0.03" diaginertia="1e-5 1e-5 1e-5"/>
                  <geom name="finger_r" type="box" pos="0 0 0.02" size="0.009 0.004 0.025" rgba="0.85 0.3 0.2 1"/>
                  <geom name="tooth_r" type="box" pos="0 0.0035 -0.0055" size="0.009 0.0035 0.0015" rgba="0.85 0.3 0.2 1"/>
                  <geom name="cap_r" type="box" pos="0 0.0035 0.0055" size="0.009 0.0035 0.0015" rgba="0.85 0.3 0.2 1"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <contact>
    <pair geom1="finger_l" geom2="handle" condim="4" friction="1.2 1.2 0.01 0.0001 0.0001"/>
    <pair geom1="finger_r" geom2="handle" condim="4" friction="1.2 1.2 0.01 0.0001 0.0001"/>
    <pair geom1="tooth_l" geom2="handle"/>
    <pair geom1="tooth_r" geom2="handle"/>
    <pair geom1="cap_l" geom2="handle"/>
    <pair geom1="cap_r" geom2="handle"/>
    <pair geom1="handle" geom2="cradle_a"/>
    <pair geom1="handle" geom2="cradle_b"/>
    <pair geom1="handle" geom2="table"/>
    <pair geom1="finger_l" geom2="table"/>
    <pair geom1="finger_r" geom2="table"/>
    <pair geom1="jaw_l" geom2="flange" friction="0.3"/>
    <pair geom1="jaw_r" geom2="flange" friction="0.3"/>
    <pair geom1="jaw_back" geom2="flange" friction="0.3"/>
    <pair geom1="jaw_l" geom2="nut_0" friction="0.3"/>
    <pair geom1="jaw_l" geom2="nut_1" friction="0.3"/>
    <pair geom1="jaw_l" geom2="nut_2" friction="0.3"/>
    <pair geom1="jaw_r" geom2="nut_0" friction="0.3"/>
    <pair geom1="jaw_r" geom2="nut_1" friction="0.3"/>
    <pair geom1="jaw_r" geom2="nut_2" friction="0.3"/>
    <pair geom1="jaw_l" geom2="nut_t0" friction="0.3"/>
    <pair geom1="jaw_l" geom2="nut_t1" friction="0.3"/>
    <pair geom1="jaw_l" geom2="nut_t2" friction="0.3"/>
    <pair geom1="jaw_r" geom2="nut_t0" friction="0.3"/>
    <pair geom1="jaw_r" geom2="nut_t1" friction="0.3"/>
    <pair geom1="jaw_r" geom2="nut_t2" friction="0.3"/>
  </contact>

  <actuator>
    <position name="hand_x" class="hand_slide" joint="hand_x"/>
    <position name="hand_y" class="hand_slide" joint="hand_y"/>
    <position name="hand_z" class="hand_slide" joint="hand_z" ctrlrange="-0.02 0.5"/>
    <position name="hand_yaw" class="hand_hinge" joint="hand_yaw"/>
    <position name="hand_pitch" class="hand_hinge" joint="hand_pitch"/>
    <position name="hand_roll" class="hand_hinge" joint="hand_roll"/>
    <motor name="finger_l" class="finger" joint="finger_l"/>
    <motor name="finger_r" class="finger" joint="finger_r"/>
  </actuator>
</mujoco>
