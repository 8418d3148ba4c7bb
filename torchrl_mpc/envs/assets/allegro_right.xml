<!--
  Allegro Hand V3, right hand, mounted palm-up. Written for torchrl_mpc from the public facts in
  shared/notes/allegro-hand-facts.md (joint axes and ranges, link offsets, primitive collision sizes,
  link masses); not derived from any third-party model file.

  Frames: inside `palm` the fingers extend along +z and flex towards +x, so the palm's inner face is
  its +x side. The palm body is rotated so that +x points up (world +z) and the fingers point along
  world -x. The object is added programmatically (torchrl_mpc/envs/scene.py), so a new geometry is a
  parameter change.

  Collision: hand geoms have contype=1 conaffinity=0 (they never collide with each other: cheaper,
  and the real hand's self-collisions do not matter for this task); the object has conaffinity=1.
-->
<mujoco model="allegro_right">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" cone="pyramidal"/>

  <default>
    <default class="allegro">
      <joint damping="0.15" armature="0.0005" frictionloss="0.005"/>
      <!-- forcerange: the driver's joint torque limit, "maxTorque = 0.7 N.m" (simlabrobotics/allegro_hand_ros,
           allegro_hand_controllers/src/allegro_node_velsat.cpp). No joint speed limit is modelled: that driver caps
           speed at 10 rad/s, and under our fastest learned policy the fastest joint's speed stays below it (measured
           by experiments/plant_fidelity/plant_fidelity.py: experiments/plant_fidelity/joint_speeds.json). -->
      <position kp="3.0" forcerange="-0.7 0.7"/>
      <geom type="box" contype="1" conaffinity="0" friction="0.2 0.005 0.0001" condim="3"
            rgba="0.15 0.15 0.15 1" solref="0.004 1"/>
      <default class="tip">
        <geom type="capsule" size="0.012 0.010" pos="0 0 0.0157" friction="0.65 0.005 0.0001"
              condim="4" rgba="0.85 0.85 0.85 1"/>
      </default>
      <default class="base">
        <joint axis="0 0 1" range="-0.47 0.47"/>
        <geom size="0.0098 0.01375 0.0082" pos="0 0 0.0082" mass="0.0072"/>
      </default>
      <default class="proximal">
        <joint axis="0 1 0" range="-0.196 1.61"/>
        <geom size="0.0098 0.01375 0.027" pos="0 0 0.027" mass="0.0273"/>
      </default>
      <default class="medial">
        <joint axis="0 1 0" range="-0.174 1.709"/>
        <geom size="0.0098 0.01375 0.0192" pos="0 0 0.0192" mass="0.0185"/>
      </default>
      <default class="distal">
        <joint axis="0 1 0" range="-0.227 1.618"/>
        <geom size="0.0098 0.01375 0.008" pos="0 0 0.008" mass="0.0075"/>
      </default>
    </default>
  </default>

  <worldbody>
    <light name="key" pos="0.1 -0.3 0.7" dir="-0.2 0.5 -1" diffuse="0.8 0.8 0.8"/>
    <light name="fill" pos="-0.3 0.3 0.6" dir="0.4 -0.4 -1" diffuse="0.4 0.4 0.4"/>
    <camera name="front" pos="0.28 -0.34 0.52" xyaxes="0.77 0.64 0 -0.33 0.4 0.86"/>
    <camera name="side" pos="0.02 -0.42 0.36" xyaxes="1 0 0 0 0.35 0.94"/>

    <!-- quat rotates palm +x to world +z; fingers (+z) to world -x. -->
    <body name="palm" pos="0 0 0.3" quat="0.7071068 0 -0.7071068 0" childclass="allegro">
      <geom name="palm" size="0.0204 0.0565 0.0475" pos="-0.0093 0 -0.0475" mass="0.4"/>
      <site name="palm_center" pos="0.0111 0 -0.045" size="0.003" rgba="1 0 0 0.3"/>

      <!-- index (ff) -->
      <body name="ff_base" pos="0 0.0435 -0.001542" quat="0.999048 -0.0436194 0 0">
        <joint name="ffj0" class="base"/>
        <geom class="base"/>
        <body name="ff_proximal" pos="0 0 0.0164">
          <joint name="ffj1" class="proximal"/>
          <geom class="proximal"/>
          <body name="ff_medial" pos="0 0 0.054">
            <joint name="ffj2" class="medial"/>
            <geom class="medial"/>
            <body name="ff_distal" pos="0 0 0.0384">
              <joint name="ffj3" class="distal"/>
              <geom class="distal"/>
              <geom name="ff_tip" class="tip" mass="0.0068"/>
              <site name="ff_tip" pos="0 0 0.0257" size="0.002"/>
            </body>
          </body>
        </body>
      </body>

      <!-- middle (mf) -->
      <body name="mf_base" pos="0 0 0.0007">
        <joint name="mfj0" class="base"/>
        <geom class="base"/>
        <body name="mf_proximal" pos="0 0 0.0164">
          <joint name="mfj1" class="proximal"/>
          <geom class="proximal"/>
          <body name="mf_medial" pos="0 0 0.054">
            <joint name="mfj2" class="medial"/>
            <geom class="medial"/>
            <body name="mf_distal" pos="0 0 0.0384">
              <joint name="mfj3" class="distal"/>
              <geom class="distal"/>
              <geom name="mf_tip" class="tip" mass="0.0068"/>
              <site name="mf_tip" pos="0 0 0.0257" size="0.002"/>
            </body>
          </body>
        </body>
      </body>

      <!-- ring (rf) -->
      <body name="rf_base" pos="0 -0.0435 -0.001542" quat="0.999048 0.0436194 0 0">
        <joint name="rfj0" class="base"/>
        <geom class="base"/>
        <body name="rf_proximal" pos="0 0 0.0164">
          <joint name="rfj1" class="proximal"/>
          <geom class="proximal"/>
          <body name="rf_medial" pos="0 0 0.054">
            <joint name="rfj2" class="medial"/>
            <geom class="medial"/>
            <body name="rf_distal" pos="0 0 0.0384">
              <joint name="rfj3" class="distal"/>
              <geom class="distal"/>
              <geom name="rf_tip" class="tip" mass="0.0068"/>
              <site name="rf_tip" pos="0 0 0.0257" size="0.002"/>
            </body>
          </body>
        </body>
      </body>

      <!-- thumb (th) -->
      <body name="th_base" pos="-0.0182 0.019333 -0.045987" quat="0.477714 -0.521334 -0.521334 -0.477714">
        <joint name="thj0" axis="-1 0 0" range="0.263 1.396"/>
        <geom size="0.0179 0.017 0.02275" pos="-0.0179 0.009 0.0145" mass="0.0383"/>
        <body name="th_proximal" pos="-0.027 0.005 0.0399">
          <joint name="thj1" axis="0 0 1" range="-0.105 1.163"/>
          <geom size="0.0098 0.01375 0.00885" pos="0 0 0.00885" mass="0.0072"/>
          <body name="th_medial" pos="0 0 0.0177">
            <joint name="thj2" axis="0 1 0" range="-0.189 1.644"/>
            <geom size="0.0098 0.01375 0.0257" pos="0 0 0.0257" mass="0.0225"/>
            <body name="th_distal" pos="0 0 0.0514">
              <joint name="thj3" axis="0 1 0" range="-0.162 1.719"/>
              <geom size="0.0098 0.01375 0.0157" pos="0 0 0.0157" mass="0.0163"/>
              <geom name="th_tip" class="tip" pos="0 0 0.0313" mass="0.0068"/>
              <site name="th_tip" pos="0 0 0.0413" size="0.002"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <contact>
    <exclude body1="palm" body2="th_base"/>
    <exclude body1="palm" body2="th_proximal"/>
  </contact>

  <actuator>
    <position name="ffa0" joint="ffj0" class="allegro" ctrlrange="-0.47 0.47"/>
    <position name="ffa1" joint="ffj1" class="allegro" ctrlrange="-0.196 1.61"/>
    <position name="ffa2" joint="ffj2" class="allegro" ctrlrange="-0.174 1.709"/>
    <position name="ffa3" joint="ffj3" class="allegro" ctrlrange="-0.227 1.618"/>
    <position name="mfa0" joint="mfj0" class="allegro" ctrlrange="-0.47 0.47"/>
    <position name="mfa1" joint="mfj1" class="allegro" ctrlrange="-0.196 1.61"/>
    <position name="mfa2" joint="mfj2" class="allegro" ctrlrange="-0.174 1.709"/>
    <position name="mfa3" joint="mfj3" class="allegro" ctrlrange="-0.227 1.618"/>
    <position name="rfa0" joint="rfj0" class="allegro" ctrlrange="-0.47 0.47"/>
    <position name="rfa1" joint="rfj1" class="allegro" ctrlrange="-0.196 1.61"/>
    <position name="rfa2" joint="rfj2" class="allegro" ctrlrange="-0.174 1.709"/>
    <position name="rfa3" joint="rfj3" class="allegro" ctrlrange="-0.227 1.618"/>
    <position name="tha0" joint="thj0" class="allegro" ctrlrange="0.263 1.396"/>
    <position name="tha1" joint="thj1" class="allegro" ctrlrange="-0.105 1.163"/>
    <position name="tha2" joint="thj2" class="allegro" ctrlrange="-0.189 1.644"/>
    <position name="tha3" joint="thj3" class="allegro" ctrlrange="-0.162 1.719"/>
  </actuator>
</mujoco>
