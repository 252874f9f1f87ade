<!--
  Aerobat in a scene: sky, far ground, backdrops, light and cameras.  Units: SI (m, kg, s, rad).

  The robot flies free: nothing in this scene collides with it (it has no collision geoms), so
  nothing is drawn where it could seem to pass through.  Without lift it falls 4.9·t² m
  (19.6 m in 2 s); with the paper's gait about 5 m in 2 s.  The ground is 50 m below the
  start, out of reach of every shipped run (3 s of free fall is 44 m).  Two upright backdrops
  with 1-m squares, behind the robot as the cameras see it, show the fall and the drift:
  the robot moves across them and never reaches them.
-->
<mujoco model="aerobat scene in flight">
  <include file="aerobat_flight.xml"/>

  <statistic center="0 0 1" extent="0.6"/>

  <visual>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3" specular="0 0 0"/>
    <rgba haze="0.15 0.25 0.35 1"/>
    <global azimuth="-90" elevation="-15"/>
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
    <!-- scenery only (contype = conaffinity = 0): 10-m squares 50 m below the start -->
    <geom name="ground" type="plane" pos="0 0 -50" size="200 200 1" material="ground"
          contype="0" conaffinity="0"/>
    <!-- backdrops, 1-m squares, from 10 m above the start to the ground: one 6 m behind the
         robot (-x, where the headwind drifts it), one 4 m to its right (-y) -->
    <geom name="backdrop_back" type="plane" pos="-6 0 -20" zaxis="1 0 0" size="30 40 1" material="backdrop"
          contype="0" conaffinity="0"/>
    <geom name="backdrop_right" type="plane" pos="-2 -4 -20" zaxis="0 1 0" size="40 30 1" material="backdrop"
          contype="0" conaffinity="0"/>
    <camera name="side" mode="targetbody" target="torso" pos="0 -1.5 1.2"/>
    <!-- far and wide, fixed in the world: the whole 2-s fall in one view -->
    <camera name="fall" mode="targetbody" target="torso" pos="4 2.5 0" fovy="60"/>
  </worldbody>
</mujoco>
