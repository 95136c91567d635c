<!--
A UR arm for the hand-eye calibration environment: the structure every UR shares, written out with
the UR10's (CB3) numbers. services/robot/model.py sets each arm's numbers from its table
(services/robot/arms.py: geometry, inertials, drives, servo gains), so the UR10 built there is this
file and the other URs are this file with their own numbers; the comments below tell how the UR10's
were found, and the builder follows the same rules.

Written from Universal Robots' published DH parameters and link masses/centres of mass. Every
body frame is a DH frame, so joint zeros and signs are the UR controller's and joint goals can be
sent to a real UR10 with movej; the root body is the DH base frame 0 (z up along shoulder_pan).
Body k sits in body k-1 at the fixed part of DH transform k-1, Tz(d) Tx(a) Rx(alpha), and turns
about its own z axis:

  joint           d (m)      a (m)     alpha
  shoulder_pan    0.1273     0         pi/2
  shoulder_lift   0         -0.612     0
  elbow           0         -0.5723    0
  wrist_1         0.163941   0         pi/2
  wrist_2         0.1157     0        -pi/2
  wrist_3         0.0922     0         0

A 15 cm needle sits on the flange along flange z; its end is the site "tip"
(kinematics.TOOL_OFFSET_M must match).

Link inertials: published masses and centres of mass (given by UR in DH frame k, moved here into
body k by Tz(d) Tx(a) Rx(alpha)); inertia tensors are solid cylinders of the link's size.

Collisions are off (contype/conaffinity 0): the needle only has to reach points in free space,
the task boxes keep the arm clear of itself, and skipping collision detection roughly halves the
cost of a step.
-->
<mujoco model="ur10">
  <compiler angle="radian" autolimits="true"/>

  <!--
  implicitfast integrates the servo and motor damping implicitly, so the stiff, heavily damped
  position servos stay stable and accurate at a coarse 16 ms step: the servos run at
  omega*dt = 0.96 (wrists 1.6), where the implicit damping makes each step contract the error
  fastest (a scalar model settles in ~16 steps here against ~30 at omega*dt = 0.4), and a move
  settles in ~14 (3 mm) to ~40 (17 cm) steps. Stiffer servos at this step go unstable through the
  joints' coupling; that was measured, not guessed. A servo at its torque limit loses that implicit
  damping and can fall into a two-step limit cycle (0.2 % of moves); UR10Sim.move_to finishes such
  a move at half the step (services/robot/sim.py, SETTLE_FALLBACK_STEPS).
  -->
  <option integrator="implicitfast" timestep="0.016"/>

  <default>
    <default class="ur10">
      <geom type="capsule" contype="0" conaffinity="0" group="2" material="grey"/>
      <joint axis="0 0 1" range="-6.283185 6.283185"/>
      <!--
      Joint damping models the motor's torque-speed curve: with the servo at its torque limit F,
      the net torque F - damping*qdot vanishes at the no-load speed F / damping. The no-load
      speeds (1.74 rad/s for the size 4 and 3 joints, 2.73 rad/s for the wrists) sit below the
      UR10's rated 2.09 and 3.14 rad/s because the joints push each other: on 0.17 m tip steps
      the observed peaks then stay within the rated speeds.
      Armature is the rotor inertia reflected through the ~100:1 harmonic drive.
      -->
      <default class="size4">
        <joint damping="190" armature="1.0"/>
        <position forcerange="-330 330" ctrlrange="-6.283185 6.283185"/>
      </default>
      <default class="size3">
        <joint damping="86" armature="0.5" range="-3.141593 3.141593"/>
        <position forcerange="-150 150" ctrlrange="-3.141593 3.141593"/>
      </default>
      <default class="size2">
        <joint damping="20.5" armature="0.1"/>
        <position forcerange="-56 56" ctrlrange="-6.283185 6.283185"/>
      </default>
    </default>
    <default class="marker">
      <site group="1" rgba="1 0.2 0.2 1"/>
    </default>
  </default>

  <asset>
    <material name="grey" rgba="0.7 0.72 0.75 1"/>
    <material name="blue" rgba="0.25 0.45 0.7 1"/>
    <material name="steel" rgba="0.85 0.85 0.9 1"/>
  </asset>

  <worldbody>
    <light name="top" pos="0 0 3" dir="0 0 -1" directional="true"/>

    <!--
    Bodies with gravcomp="1" are carried by the controller's gravity compensation, as on the
    real UR10, so the position servos settle without a steady-state sag.
    -->
    <body name="base" childclass="ur10">
      <geom name="base" type="cylinder" size="0.075 0.04" pos="0 0 0.04" material="blue"/>

      <body name="shoulder_link" gravcomp="1">
        <inertial mass="7.1" pos="0.021 -0.027 0.1273" diaginertia="0.0292 0.0292 0.0200"/>
        <joint name="shoulder_pan" class="size4"/>
        <geom fromto="0 0 0.06 0 0 0.1273" size="0.075"/>

        <body name="upper_arm_link" pos="0 0 0.1273" quat="0.70710678 0.70710678 0 0" gravcomp="1">
          <inertial mass="12.7" pos="-0.232 0 0.158" diaginertia="0.0229 0.4078 0.4078"/>
          <joint name="shoulder_lift" class="size4"/>
          <geom fromto="0 0 0 0 0 0.22" size="0.075" material="blue"/>
          <geom fromto="0 0 0.176 -0.612 0 0.176" size="0.06"/>

          <body name="forearm_link" pos="-0.612 0 0" gravcomp="1">
            <inertial mass="4.27" pos="-0.3323 0 0.068" diaginertia="0.0043 0.1187 0.1187"/>
            <joint name="elbow" class="size3"/>
            <geom fromto="0 0 0.03 0 0 0.2" size="0.06" material="blue"/>
            <geom fromto="0 0 0.04 -0.5723 0 0.04" size="0.045"/>

            <body name="wrist_1_link" pos="-0.5723 0 0" gravcomp="1">
              <inertial mass="2.0" pos="0 -0.018 0.170941" diaginertia="0.0034 0.0034 0.0020"/>
              <joint name="wrist_1" class="size2"/>
              <geom fromto="0 0 0 0 0 0.2" size="0.045" material="blue"/>

              <body name="wrist_2_link" pos="0 0 0.163941" quat="0.70710678 0.70710678 0 0" gravcomp="1">
                <inertial mass="2.0" pos="0 0.018 0.1087" diaginertia="0.0034 0.0034 0.0020"/>
                <joint name="wrist_2" class="size2"/>
                <geom fromto="0 0 0.04 0 0 0.14" size="0.045" material="blue"/>

                <body name="wrist_3_link" pos="0 0 0.1157" quat="0.70710678 -0.70710678 0 0" gravcomp="1">
                  <inertial mass="0.365" pos="0 0 0.0662" diaginertia="0.00023 0.00023 0.00037"/>
                  <joint name="wrist_3" class="size2"/>
                  <geom fromto="0 0 0.04 0 0 0.0922" size="0.045" material="blue"/>
                  <geom name="needle" fromto="0 0 0.0922 0 0 0.2422" size="0.003" material="steel"/>
                  <site name="flange" pos="0 0 0.0922" size="0.005" group="4"/>
                  <site name="tip" pos="0 0 0.2422" size="0.004" class="marker"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>

    <!--
    The code places these two each step. The camera is MuJoCo's: it looks along its body's -z
    with +y up (not OpenCV's optical axes).
    -->
    <body name="camera" mocap="true">
      <camera name="camera" fovy="60"/>
      <geom type="box" size="0.04 0.03 0.02" pos="0 0 0.02" contype="0" conaffinity="0" group="2"
            rgba="0.15 0.15 0.15 1"/>
    </body>
    <body name="target" mocap="true">
      <site name="target" type="sphere" size="0.006" class="marker" rgba="0.2 0.9 0.2 1"/>
    </body>
  </worldbody>

  <!--
  Servo gains from the joint-space inertia I (mass matrix diagonal, armature included) in the
  3-D task's home pose: kp = omega^2 I and kv = 2 omega I - damping, i.e. critically damped
  together with the motor damping, at omega = 60 rad/s for the big joints and 100 rad/s for the
  wrists. Where the motor damping alone exceeds 2 omega I (wrist_3) kv is 0 and that servo is
  slightly overdamped. I = 6.23, 6.62, 2.81, 0.137, 0.104, 0.100 kg m^2.
  -->
  <actuator>
    <position name="shoulder_pan" joint="shoulder_pan" class="size4" kp="22428" kv="557.6"/>
    <position name="shoulder_lift" joint="shoulder_lift" class="size4" kp="23832" kv="604.4"/>
    <position name="elbow" joint="elbow" class="size3" kp="10116" kv="251.2"/>
    <position name="wrist_1" joint="wrist_1" class="size2" kp="1370" kv="6.9"/>
    <position name="wrist_2" joint="wrist_2" class="size2" kp="1040" kv="0.3"/>
    <position name="wrist_3" joint="wrist_3" class="size2" kp="1000" kv="0"/>
  </actuator>
</mujoco>
