<!--
  Aerobat in a scene: sky, far ground, backdrops, light and cameras.  Units: SI (m, kg, s, rad).

  The robot flies free: nothing in this scene collides with it (it has no collision geoms), so
  nothing is drawn where it could seem to pass through.  Opened in a viewer it starts at rest,
  torso at z = 1 m, and in its first 10 s (docs/VIEWING.md has the measurements) this file's
  robot, with no air, falls freely (4.9·t² m: 490 m); scene_aero.xml's, its servos holding the
  hinges at zero in the -2 m/s wind, tumbles 98 m down and 51 m downwind (-x); scene_flight.xml's,
  flapping the paper's gait, sinks 25 m and drifts 10 m downwind.  The scenery holds all three
  for those 10 s:

    backdrop_side   1-m squares in the plane y = -4 m, parallel to the fall and the drift, so no
                    robot ever reaches it: x from -60 m to +40 m, z from +10 m to -550 m;
    backdrop_far    1-m squares across the drift at x = -60 m, behind the downwind end;
    ground          10-m squares at z = -550 m (the free fall reaches it at 10.6 s).

  Past that the cameras that move with the robot keep it in view in front of the sky.

  Cameras, in the order the viewer cycles them (`]`): this file's, then the robot's.
    follow  the default view (<global cameraid="0">): 0.75 m from the robot's centre of mass,
            from its front-left (azimuth -150 deg) and 20 deg above, moving with it and never
            turning (mode trackcom of the world body, whose subtree is the whole robot); the view
            of `aerobat render`'s default camera (aerobat_mj.render.FOLLOW_CAMERA).
    side    1 m to the robot's left (+y) and 10 deg above, moving with it the same way: side-on,
            in front of backdrop_side, so the fall and the drift are the squares streaming past.
    fall    fixed in the world and wide, turning to follow the torso: a view of the start (the
            first 2 s; the robot is a speck after that).
    track   (aerobat.xml) moves with the torso, front-left and above, 0.75 m away.
-->
<mujoco model="aerobat scene with air">
  <include file="aerobat_aero.xml"/>

  <statistic center="0 0 1" extent="0.6"/>

  <visual>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3" specular="0 0 0"/>
    <rgba haze="0.15 0.25 0.35 1"/>
    <!-- cameraid: the index of `follow` (the world's cameras compile first, in file order) -->
    <global azimuth="-90" elevation="-15" cameraid="0"/>
    <map znear="0.01" zfar="200"/>
  </visual>

  <asset>
    <texture type="skybox" builtin="gradient" rgb1="0.4 0.6 0.8" rgb2="0 0 0" width="512" height="3072"/>
    <texture type="2d" name="ground" builtin="checker" mark="edge" rgb1="0.2 0.3 0.4" rgb2="0.1 0.2 0.3"
             markrgb="0.8 0.8 0.8" width="300" height="300"/>
    <texture type="2d" name="backdrop" builtin="checker" mark="edge" rgb1="0.78 0.8 0.82" rgb2="0.62 0.66 0.7"
             markrgb="0.3 0.32 0.35" width="300" height="300"/>
    <!-- texuniform: texrepeat is per metre; a checker tile holds 2 x 2 squares -->
    <material name="ground" texture="ground" texuniform="true" texrepeat="0.1 0.1" reflectance="0"/>
    <material name="backdrop" texture="backdrop" texuniform="true" texrepeat="0.5 0.5" reflectance="0"/>
  </asset>

  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <!-- scenery only (contype = conaffinity = 0) -->
    <geom name="ground" type="plane" pos="-10 0 -550" size="200 200 1" material="ground"
          contype="0" conaffinity="0"/>
    <geom name="backdrop_side" type="plane" pos="-10 -4 -270" zaxis="0 1 0" size="50 280 1"
          material="backdrop" contype="0" conaffinity="0"/>
    <geom name="backdrop_far" type="plane" pos="-60 26 -270" zaxis="1 0 0" size="280 30 1"
          material="backdrop" contype="0" conaffinity="0"/>
    <!-- pos: the offset from the robot's centre of mass at qpos0, (0, 0, 1.15118) m, that
         azimuth, elevation and distance give; xyaxes: the camera's right and up -->
    <camera name="follow" mode="trackcom" pos="0.61035 0.35238 1.40770"
            xyaxes="-0.5 0.86603 0 -0.29620 -0.17101 0.93969"/>
    <camera name="side" mode="trackcom" pos="0 0.98481 1.32483" xyaxes="-1 0 0 0 -0.17365 0.98481"/>
    <camera name="fall" mode="targetbody" target="torso" pos="4 2.5 0" fovy="60"/>
  </worldbody>
</mujoco>
