<!--
  Aerobat: the five-body flapping bat robot of Sihite & Ramezani,
  "Enforcing nonholonomic constraints in Aerobat, a roosting flapping wing model".

  Units: SI throughout (m, kg, s, rad, N, N·m).  Masses and principal inertias
  are Table I of the paper converted exactly (1 g = 1e-3 kg,
  1 g·cm² = 1e-7 kg·m²); lengths are Table I's l1, l2, l3 (1 mm = 1e-3 m).

  Frames (paper eq. rotation_matrices .. linear_position):
    torso      body frame B: x forward (roll axis), y left, z up; origin at the
               torso's centre of mass; the model's only free joint.
    arm_*      origin at the shoulder, l1 = [0, ±25, 25] mm from the torso CoM.
               R_A = Rz(θm)·Rx(θp): the mediolateral hinge (z) comes first,
               then the plunge hinge (x).  CoM at l2/2 = [0, 0, 25] mm.
    wing_*     origin at the elbow, l2 = [0, 0, 50] mm along the arm.
               R_W = Rx(θe)·Rz(θf): elbow hinge (x), then feathering (z).
               CoM at l3 = [0, 0, 150] mm from the elbow.  The plate spans
               e_r = +z_W (0..150 mm), its chord e_c = +x_W (±75 mm, leading
               edge at +x), its aerodynamic normal is e_n = -y_W on the left
               and +y_W on the right.
  The right side is the mirror image of the left through the body's x-z plane:
  its hinge axes are negated, so equal joint angles on both sides give
  mirror-symmetric poses.

  Actuators are position servos, listed in the paper's joint order
  [plunge, mediolateral, elbow, feathering], left then right, so ctrl is in
  paper order (qpos is in tree order: mediolateral before plunge).  ctrlrange
  is each hinge's working range: every pose of the paper's gait and perching
  manoeuvre and of the committed optimised ones, with at least 20 degrees to
  spare (docs/REPRODUCTION.md).  The hinges themselves are unlimited, so no
  limit constraint ever acts.

  The servos are matched to MuJoCo's default 2 ms step, so the robot stays
  stable when it is attached into another world (Euler, 2 ms) and at any step
  up to 2 ms, for every ctrl in range: kp = I·ω₀², damping 2·I·ω₀, I the
  hinge's effective inertia at the paper gait's mean pose, ω₀ = 2π·1.17 Hz,
  chosen so that the stiffest servo mode over the ctrlrange box (r·ω₀, r = 68: the
  arm's 4e-9 kg·m² spin between the mediolateral and feathering servos when an
  elbow is straight) has ω·h = 1 at h = 2 ms.  The servo damping is the
  hinge's joint damping, which every integrator but RK4 (Euler included)
  treats implicitly; an actuator kv is explicit under Euler.  These servos are
  soft: they hold a pose; aerobat_mj sets its own 320 Hz servos at
  run time (or none: its exact constraint strips them, damping included).
  For stiffer servos at a smaller step h, scale ω₀ by 2 ms / h
  (scripts/update_model_gains.py, option timestep, regenerates them).  For velocity
  feed-forward, command ctrl = θ_ref + (d/kp)·θ̇_ref with d the joint damping.

  Nothing collides: every geom is visual (massless, contype = conaffinity = 0),
  so the mass properties are Table I's exactly and no contact disturbs the flight.
-->
<mujoco model="aerobat in flight">
  <compiler angle="radian" autolimits="true" inertiafromgeom="false"/>

  <!-- 0.2 ms steps, implicitfast: what aerobat_mj.simulate() uses by default for the
       aerodynamics; the servos alone would be stable up to 2 ms with Euler too.
       aerobat_mj sets its own step and integrator at run time. Gravity in m/s². -->
  <option timestep="0.0002" integrator="RK4" gravity="0 0 -9.81"/>

  <visual>
    <global offwidth="1280" offheight="720"/>
  </visual>

  <default>
    <default class="aerobat">
      <joint type="hinge" limited="false" damping="0" armature="0"/>
      <!-- kp in N·m/rad; joint damping (the servo's velocity gain) in N·m·s/rad;
           ctrlrange in rad: the working range (see the header).  Gains from
           scripts/update_model_gains.py. -->
      <position kv="0"/>
      <default class="plunge">
        <joint axis="1 0 0"/>
        <position kp="0.0015562" ctrlrange="-3.6652 1.0472"/>
        <default class="plunge_mirror">
          <joint axis="-1 0 0"/>
        </default>
      </default>
      <default class="mediolateral">
        <joint axis="0 0 1"/>
        <position kp="0.00098762" ctrlrange="-2.0944 1.5708"/>
        <default class="mediolateral_mirror">
          <joint axis="0 0 -1"/>
        </default>
      </default>
      <default class="elbow">
        <joint axis="1 0 0"/>
        <position kp="0.0015873" ctrlrange="-2.618 1.0472"/>
        <default class="elbow_mirror">
          <joint axis="-1 0 0"/>
        </default>
      </default>
      <default class="feathering">
        <joint axis="0 0 1"/>
        <position kp="1.1378e-05" ctrlrange="-2.0944 2.0944"/>
        <default class="feathering_mirror">
          <joint axis="0 0 -1"/>
        </default>
      </default>
      <default class="visual">
        <geom type="capsule" contype="0" conaffinity="0" group="2" density="0" mass="0"/>
        <default class="torso_visual">
          <geom type="ellipsoid" size="0.045 0.016 0.016" rgba="0.45 0.36 0.3 1"/>
        </default>
        <default class="arm_visual">
          <geom type="capsule" size="0.004" fromto="0 0 0 0 0 0.05" rgba="0.92 0.92 0.9 1"/>
        </default>
        <default class="wing_visual">
          <!-- the plate: chord ±75 mm along x, span 0..150 mm along z -->
          <geom type="box" size="0.075 0.0008 0.075" pos="0 0 0.075" rgba="0.62 0.45 0.36 0.9"/>
        </default>
        <default class="spar_visual">
          <geom type="capsule" size="0.002" rgba="0.92 0.92 0.9 1"/>
        </default>
      </default>
    </default>
  </default>

  <!-- the wing aerodynamics: a native MuJoCo engine plugin (aerobat_mj/native/strip_aero.c),
       registered by `import mujoco` once aerobat-mj is installed -->
  <extension>
    <plugin plugin="aerobat.strip_aero">
      <instance name="aero">
        <config key="model" value="quasi-steady"/>  <!-- quasi-steady | paper (docs/REPRODUCTION.md) -->
        <config key="n_strips" value="16"/>  <!-- spanwise strips per wing -->
        <config key="wind" value="-2 0 0"/>  <!-- initial air velocity, world frame, m/s (plugin_state, per simulation) -->
        <config key="chord" value="0.15"/>  <!-- plate chord w_c, m (Table I) -->
        <config key="span" value="0.15"/>  <!-- plate span w_r, m (Table I) -->
        <config key="density" value="1"/>  <!-- air density, kg/m^3 (Table I) -->
        <config key="airspeed" value="20"/>  <!-- m/s the world's timestep must integrate stably (docs/PLUGINS.md) -->
      </instance>
    </plugin>
    <!-- the paper's joint-acceleration constraint: exact λ at every integrator stage
         (aerobat_mj/native/gait_constraint.c); its config is the reset value of the
         per-simulation gait state (plugin_state) -->
    <plugin plugin="aerobat.gait_constraint">
      <instance name="gait">
        <config key="k1" value="-75.299999999999997 -16.199999999999999 -50.700000000000003 -9.1999999999999993 45 17.300000000000001 27.199999999999999 29.100000000000001 -91 -112 -92.5"/>  <!-- [θ̄p θ̄m θ̄e θ̄f Ap Am Ae Af φm φe φf], degrees (eq. optimized_parameters) -->
        <config key="frequency" value="10"/>  <!-- flapping frequency, Hz -->
        <config key="perching" value="off"/>  <!-- add the perching offset (eq. offset_trajectory) -->
        <config key="t0" value="1.0724"/>  <!-- offset start, s -->
        <config key="T" value="0.20000000000000001"/>  <!-- offset ramp time, s -->
        <config key="d" value="-55.700000000000003 0 0 -16.600000000000001"/>  <!-- offset [dp dm de df], degrees -->
        <config key="symmetry" value="paper"/>  <!-- paper: -d on the right wing; mirror: +d -->
        <config key="target" value="closed"/>  <!-- open: θ̈_c = θ̈_r; closed: eq. optimization_2_constraints -->
        <config key="kp" value="120"/>  <!-- closed-loop gain, 1/s^2 -->
        <config key="kd" value="120"/>  <!-- closed-loop gain, 1/s -->
        <config key="feedforward" value="true"/>  <!-- add θ̈_r in the closed loop -->
      </instance>
    </plugin>
  </extension>

  <worldbody>
    <body name="torso" pos="0 0 1" childclass="aerobat">
      <freejoint name="root"/>
      <!-- Table I: m_B = 5 g, I_B = [0.625, 3.65, 3.65] g·cm² -->
      <inertial pos="0 0 0" mass="0.005" diaginertia="6.25e-08 3.65e-07 3.65e-07"/>
      <geom name="torso_visual" class="torso_visual"/>
      <geom name="head_visual" class="visual" type="sphere" size="0.013" pos="0.045 0 0.004" rgba="0.3 0.27 0.27 1"/>
      <geom name="shoulder_bar_visual" class="spar_visual" fromto="0 -0.025 0.025 0 0.025 0.025"/>
      <geom name="shoulder_post_visual" class="spar_visual" fromto="0 0 0 0 0 0.025"/>
      <site name="imu" pos="0 0 0" size="0.004"/>
      <camera name="track" mode="track" pos="0.610 0.352 0.257" xyaxes="-0.500 0.866 0 -0.296 -0.171 0.940" fovy="45"/>

      <body name="arm_left" pos="0 0.025 0.025">
        <!-- Table I: m_A = 0.35 g, I_A = [0.147, 0.147, 0.040] g·cm² -->
        <inertial pos="0 0 0.025" mass="0.00035" diaginertia="1.47e-08 1.47e-08 4e-09"/>
        <joint name="mediolateral_left" class="mediolateral"/>
        <joint name="plunge_left" class="plunge"/>
        <geom name="arm_left_visual" class="arm_visual"/>
        <site name="shoulder_left" pos="0 0 0" size="0.003"/>
        <body name="wing_left" pos="0 0 0.05">
          <plugin instance="aero"/>
          <!-- Table I: m_W = 5.6 g, I_W = [1.05, 2.11, 2.11] g·cm² -->
          <inertial pos="0 0 0.15" mass="0.0056" diaginertia="1.05e-07 2.11e-07 2.11e-07"/>
          <joint name="elbow_left" class="elbow"/>
          <joint name="feathering_left" class="feathering"/>
          <geom name="wing_left_visual" class="wing_visual"/>
          <geom name="wing_left_spar_visual" class="spar_visual" fromto="0.0375 0 0 0.0375 0 0.15"/>
          <site name="elbow_left" pos="0 0 0" size="0.003"/>
          <site name="wingtip_left" pos="0 0 0.15" size="0.003"/>
        </body>
      </body>

      <body name="arm_right" pos="0 -0.025 0.025">
        <inertial pos="0 0 0.025" mass="0.00035" diaginertia="1.47e-08 1.47e-08 4e-09"/>
        <joint name="mediolateral_right" class="mediolateral_mirror"/>
        <joint name="plunge_right" class="plunge_mirror"/>
        <geom name="arm_right_visual" class="arm_visual"/>
        <site name="shoulder_right" pos="0 0 0" size="0.003"/>
        <body name="wing_right" pos="0 0 0.05">
          <plugin instance="aero"/>
          <inertial pos="0 0 0.15" mass="0.0056" diaginertia="1.05e-07 2.11e-07 2.11e-07"/>
          <joint name="elbow_right" class="elbow_mirror"/>
          <joint name="feathering_right" class="feathering_mirror"/>
          <geom name="wing_right_visual" class="wing_visual"/>
          <geom name="wing_right_spar_visual" class="spar_visual" fromto="0.0375 0 0 0.0375 0 0.15"/>
          <site name="elbow_right" pos="0 0 0" size="0.003"/>
          <site name="wingtip_right" pos="0 0 0.15" size="0.003"/>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <!-- the exact constraint drives the eight hinges, paper order; its forces are λ, N·m.
         These actuators take no control input (ctrl is ignored). -->
    <plugin name="plunge_left" joint="plunge_left" instance="gait"/>
    <plugin name="mediolateral_left" joint="mediolateral_left" instance="gait"/>
    <plugin name="elbow_left" joint="elbow_left" instance="gait"/>
    <plugin name="feathering_left" joint="feathering_left" instance="gait"/>
    <plugin name="plunge_right" joint="plunge_right" instance="gait"/>
    <plugin name="mediolateral_right" joint="mediolateral_right" instance="gait"/>
    <plugin name="elbow_right" joint="elbow_right" instance="gait"/>
    <plugin name="feathering_right" joint="feathering_right" instance="gait"/>
  </actuator>

  <sensor>
    <!-- angular momentum of the whole robot about its centre of mass, world frame, kg·m²/s -->
    <subtreeangmom name="angular_momentum" body="torso"/>
    <subtreecom name="com_pos" body="torso"/>
    <subtreelinvel name="com_vel" body="torso"/>
    <framequat name="torso_quat" objtype="body" objname="torso"/>
    <!-- body angular velocity ω_B^B, rad/s -->
    <gyro name="torso_gyro" site="imu"/>
    <!-- each wing's aerodynamic [force N, torque about the elbow N·m], world frame, left then right -->
    <plugin name="wing_wrench" instance="aero"/>
    <!-- the constraint torques λ, N·m, paper order -->
    <actuatorfrc name="lambda_plunge_left" actuator="plunge_left"/>
    <actuatorfrc name="lambda_mediolateral_left" actuator="mediolateral_left"/>
    <actuatorfrc name="lambda_elbow_left" actuator="elbow_left"/>
    <actuatorfrc name="lambda_feathering_left" actuator="feathering_left"/>
    <actuatorfrc name="lambda_plunge_right" actuator="plunge_right"/>
    <actuatorfrc name="lambda_mediolateral_right" actuator="mediolateral_right"/>
    <actuatorfrc name="lambda_elbow_right" actuator="elbow_right"/>
    <actuatorfrc name="lambda_feathering_right" actuator="feathering_right"/>
  </sensor>

  <keyframe>
    <!-- all hinges at zero: arms and wings point straight up (+z) -->
    <key name="home" qpos="0 0 1 1 0 0 0 0 0 0 0 0 0 0 0"/>
    <!-- the paper gait (eq. optimized_parameters) at t = 0, rad; ctrl in paper order -->
    <key name="paper_gait" qpos="0 0 1 1 0 0 0 -0.288013 -0.528835 -1.062719 -0.182724 -0.288013 -0.528835 -1.062719 -0.182724"/>
  </keyframe>
</mujoco>
