<!--
  SHAPER: a planar 3-link arm keeps polygons, fired by a cannon, off a target wall.

  Units are metres, kilograms and seconds; 100 px of the original pymunk program = 1 m.
  The world is the x-z plane with z up and x to the right; everything is extruded along y.
  The origin is the centre of the arena (the original's pixel (750, 425)), where the arm's base sits.
  Walls' inner faces lie on the original's wall lines: x = +-7.0 m, z = +-3.75 m, inside the
  original's 15 m x 8.5 m window, each 0.5 m thick outward (the window's edge).

  Hinge axes are (0 -1 0), so positive angles turn counter-clockwise as seen by the 'arena' camera.

  The cannon and the goal box are mocap bodies: code moves them per episode (cannon side and
  height; the goal box is mirrored to the target wall's side). The polygon is one planar body with
  one mesh geom; five convex prisms are assets, and code gives the geom the mesh of each launch's
  shape (shaper/scene.py), so a simulation only ever collides the one shape in play. As written
  here it is the original program's arrow.

  Collision: contype 1 = polygon, conaffinity 1 on everything the polygon may touch; arm links,
  walls, cannon and goal box never collide with each other. The walls' colliders are planes
  (half-spaces: nothing passes them at any speed, and a plane-convex test is cheap); boxes of the
  walls' thickness only draw them. The goal box's sides are capsules, the cheapest colliders
  against a convex mesh.
-->
<mujoco model="shaper">
  <compiler angle="radian" autolimits="true"/>

  <!-- The project's default physics (shaper/scene.py's Physics()), so the file alone is it: 120 Hz
       control, 3 physics steps of 1/360 s each, Newton 6/6 (under 4/4 and a 1/240 s step, contacts
       with the links gained energy now and then). A run's settings override these in scene.py. -->
  <option timestep="0.002777777777777778" gravity="0 0 -5" integrator="implicitfast"
          cone="pyramidal" solver="Newton" iterations="6" ls_iterations="6" jacobian="dense">
    <!-- No midphase: its bounding-volume tree is built from the geoms as compiled, and code
         changes the polygon's mesh per launch. -->
    <flag energy="disable" midphase="disable"/>
  </option>

  <size memory="2M"/>
  <statistic center="0 0 0" extent="8" meansize="0.3"/>

  <visual>
    <global offwidth="1280" offheight="720"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0.1 0.1 0.1"/>
    <quality shadowsize="0"/>
  </visual>

  <default>
    <default class="wall">
      <!-- A plane's collider is its local +z half-space boundary; group 3 is hidden by default. -->
      <geom type="plane" size="0 0 1" contype="0" conaffinity="1" condim="1" priority="1" group="3"
            rgba="0.35 0.37 0.42 1"/>
    </default>
    <default class="wall_visual">
      <geom type="box" contype="0" conaffinity="0" rgba="0.35 0.37 0.42 1"/>
    </default>
    <default class="target_marker">
      <geom type="box" contype="0" conaffinity="0" group="2"/>
    </default>
    <default class="link">
      <geom type="capsule" size="0.05" contype="0" conaffinity="1" condim="3" priority="1"
            friction="0.5 0.005 0.0001" solref="0.0084 1" rgba="0.95 0.6 0.15 1"/>
      <joint type="hinge" axis="0 -1 0" damping="0" armature="0.1"/>
    </default>
    <default class="polygon">
      <geom type="mesh" contype="1" conaffinity="0" condim="3" friction="0.5 0.005 0.0001"
            rgba="0.85 0.15 0.2 1"/>
    </default>
    <default class="goal">
      <geom type="capsule" size="0.05" contype="0" conaffinity="1" condim="1" priority="1"
            rgba="0.2 0.7 0.3 1"/>
    </default>
    <default class="joint_rate">
      <!-- Velocity actuators; the control range is the joint-rate limit in rad/s. Each joint's kv
           (below) is half its full gain, the servos of Physics() (joint_gain 0.5: a share of the
           full gains 30,000 / 4,000 / 120, each about its joint's largest inertia, stretched arm,
           over a 1/240 s step). The constraint solver sees the actuator's force explicitly while
           the implicit integrator damps it, so a servo much stiffer than that (kv 40,000 on every
           joint, as once) pressing a link into the 0.12 kg polygon made contact forces of
           kilonewtons and flung it at 100-300 m/s. -->
      <velocity ctrlrange="-4 4"/>
    </default>
  </default>

  <asset>
    <!-- Convex prisms, 0.2 m deep along y; vertices are centred on each shape's centroid. -->
    <!-- The original program's arrow: vertices (-30,0) (0,3) (10,0) (0,-3) px. -->
    <mesh name="arrow" vertex="-0.2333 -0.1 0 -0.2333 0.1 0  0.0667 -0.1 -0.03 0.0667 0.1 -0.03
                               0.1667 -0.1 0 0.1667 0.1 0  0.0667 -0.1 0.03 0.0667 0.1 0.03"/>
    <mesh name="triangle" vertex="0.16 -0.1 0 0.16 0.1 0  -0.08 -0.1 0.1386 -0.08 0.1 0.1386
                                  -0.08 -0.1 -0.1386 -0.08 0.1 -0.1386"/>
    <mesh name="square" vertex="0.1 -0.1 0.1 0.1 0.1 0.1  -0.1 -0.1 0.1 -0.1 0.1 0.1
                                -0.1 -0.1 -0.1 -0.1 0.1 -0.1  0.1 -0.1 -0.1 0.1 0.1 -0.1"/>
    <mesh name="pentagon" vertex="0.12 -0.1 0 0.12 0.1 0  0.0371 -0.1 0.1141 0.0371 0.1 0.1141
                                  -0.0971 -0.1 0.0705 -0.0971 0.1 0.0705
                                  -0.0971 -0.1 -0.0705 -0.0971 0.1 -0.0705
                                  0.0371 -0.1 -0.1141 0.0371 0.1 -0.1141"/>
    <mesh name="quad" vertex="0.1568 -0.1 0.0027 0.1568 0.1 0.0027  0.0168 -0.1 0.1027 0.0168 0.1 0.1027
                              -0.1232 -0.1 0.0327 -0.1232 0.1 0.0327
                              -0.0633 -0.1 -0.1173 -0.0633 0.1 -0.1173"/>
    <texture name="backdrop" type="2d" builtin="checker" rgb1="0.93 0.94 0.96" rgb2="0.88 0.9 0.93"
             width="256" height="256"/>
    <material name="backdrop" texture="backdrop" texrepeat="15 8.5"/>
  </asset>

  <worldbody>
    <camera name="arena" pos="0 -16.5 0" xyaxes="1 0 0 0 0 1" fovy="30"/>
    <light name="key" pos="0 -10 8" dir="0 1 -0.8" directional="true" castshadow="false"/>
    <geom name="backdrop" type="box" pos="0 0.6 0" size="7.5 0.01 4.25" material="backdrop"
          contype="0" conaffinity="0" group="1"/>

    <!-- Boundary walls. Which of left/right is the target wall depends on the cannon's side.
         Each is a plane on its inner face, its normal (local z) pointing into the arena, and a
         box 0.5 m thick outward that only draws it. -->
    <geom name="left_wall"  class="wall" pos="-7 0 0"    zaxis="1 0 0"/>
    <geom name="right_wall" class="wall" pos="7 0 0"     zaxis="-1 0 0"/>
    <geom name="ceiling"    class="wall" pos="0 0 3.75"  zaxis="0 0 -1"/>
    <geom name="floor"      class="wall" pos="0 0 -3.75" zaxis="0 0 1"/>
    <geom name="left_wall_visual"  class="wall_visual" pos="-7.25 0 0" size="0.25 0.5 4.25"/>
    <geom name="right_wall_visual" class="wall_visual" pos="7.25 0 0"  size="0.25 0.5 4.25"/>
    <geom name="ceiling_visual"    class="wall_visual" pos="0 0 4.0"   size="7.5 0.5 0.25"/>
    <geom name="floor_visual"      class="wall_visual" pos="0 0 -4.0"  size="7.5 0.5 0.25"/>

    <!-- The arm: a fixed base at the centre and three links that hang down at zero angles.
         Link lengths 1.75, 1.25, 0.5 m; 0.1 m wide; masses 10 kg per metre, as the original's
         10 per px. -->
    <body name="base" pos="0 0 0">
      <geom name="base" type="cylinder" size="0.15 0.1" zaxis="0 1 0" contype="0" conaffinity="0"
            rgba="0.2 0.2 0.25 1"/>
      <site name="link1_start" pos="0 0 0" size="0.02"/>
      <body name="link1" pos="0 0 0">
        <joint name="shoulder" class="link"/>
        <geom name="link1" class="link" fromto="0 0 0 0 0 -1.75" mass="17.5"/>
        <site name="link1_end" pos="0 0 -1.75" size="0.02"/>
        <body name="link2" pos="0 0 -1.75">
          <joint name="elbow" class="link"/>
          <geom name="link2" class="link" fromto="0 0 0 0 0 -1.25" mass="12.5"/>
          <site name="link2_start" pos="0 0 0" size="0.02"/>
          <site name="link2_end" pos="0 0 -1.25" size="0.02"/>
          <body name="link3" pos="0 0 -1.25">
            <joint name="wrist" class="link"/>
            <geom name="link3" class="link" fromto="0 0 0 0 0 -0.5" mass="5" rgba="0.9 0.45 0.1 1"/>
            <site name="link3_start" pos="0 0 0" size="0.02"/>
            <site name="link3_end" pos="0 0 -0.5" size="0.02"/>
          </body>
        </body>
      </body>
    </body>

    <!-- The cannon: a 0.25 m ball the polygon can hit, a barrel for show, and the muzzle site.
         Code places it at x = -4.5 (firing right) or +4.5 (firing left), z in [-1.25, 1.25]. -->
    <body name="cannon" mocap="true" pos="-4.5 0 0">
      <geom name="cannon" type="sphere" size="0.25" contype="0" conaffinity="1" condim="1"
            priority="1" rgba="0.15 0.15 0.18 1"/>
      <geom name="barrel" type="capsule" fromto="0 0 0 0.4 0 0" size="0.09" contype="0"
            conaffinity="0" group="1" rgba="0.3 0.3 0.35 1"/>
      <site name="muzzle" pos="0.5 0 0" size="0.03"/>
    </body>

    <!-- The goal box: three sides open towards the arm, and its region as a site. At its XML place
         it serves a cannon on the left (target wall on the right): x 3.5..5.5, z 1.75..3.25, the
         original's px (1100..1300, 100..250). Code mirrors it for a cannon on the right. -->
    <body name="goal_box" mocap="true" pos="4.5 0 2.5">
      <geom name="goal_top"    class="goal" fromto="-1.0 0 0.75 1.0 0 0.75"/>
      <geom name="goal_bottom" class="goal" fromto="-1.0 0 -0.75 1.0 0 -0.75"/>
      <geom name="goal_back"   class="goal" fromto="1.0 0 -0.75 1.0 0 0.75"/>
      <site name="goal_region" type="box" size="0.95 0.1 0.7" rgba="0.2 0.8 0.3 0.15"/>
    </body>

    <!-- The polygon: planar joints (slide x, slide z, hinge about y) keep it exactly in the plane
         with 3 degrees of freedom instead of a free joint's 6. Slide joints measure from this
         body's position. One explicit inertia serves every shape; code swaps the geom's mesh. -->
    <body name="polygon" pos="-4.0 0 0">
      <joint name="polygon_x" type="slide" axis="1 0 0"/>
      <joint name="polygon_z" type="slide" axis="0 0 1"/>
      <joint name="polygon_angle" type="hinge" axis="0 -1 0" damping="0.002"/>
      <inertial pos="0 0 0" mass="0.12" diaginertia="0.0005 0.0005 0.0005"/>
      <geom name="polygon" class="polygon" mesh="arrow"/>
    </body>
  </worldbody>

  <actuator>
    <velocity name="shoulder" class="joint_rate" joint="shoulder" kv="15000"/>
    <velocity name="elbow"    class="joint_rate" joint="elbow"    kv="2000"/>
    <velocity name="wrist"    class="joint_rate" joint="wrist"    kv="60"/>
  </actuator>

  <!-- Contact sensors, one per object: 1 while the polygon touches it. Each names only the object,
       so it matches a contact with any geom; every pair that can collide has a polygon shape in it
       (contype/conaffinity; tests/test_scene.py checks), so whichever shape is in play, it is the
       one seen. (MJX matches contact sensors by geom, not by body.) One sensor per object, not one
       per shape and object: C MuJoCo evaluates every sensor at every physics step. -->
  <sensor>
    <contact name="touch_left_wall" data="found" num="1" geom1="left_wall"/>
    <contact name="touch_right_wall" data="found" num="1" geom1="right_wall"/>
    <contact name="touch_ceiling" data="found" num="1" geom1="ceiling"/>
    <contact name="touch_floor" data="found" num="1" geom1="floor"/>
    <contact name="touch_cannon" data="found" num="1" geom1="cannon"/>
    <contact name="touch_link1" data="found" num="1" geom1="link1"/>
    <contact name="touch_link2" data="found" num="1" geom1="link2"/>
    <contact name="touch_link3" data="found" num="1" geom1="link3"/>
    <!-- The goal box's sides score only under the original program's rules (rules.RulesConfig
         goal="sides"); by default the goal region scores. -->
    <contact name="touch_goal_top" data="found" num="1" geom1="goal_top"/>
    <contact name="touch_goal_bottom" data="found" num="1" geom1="goal_bottom"/>
    <contact name="touch_goal_back" data="found" num="1" geom1="goal_back"/>
  </sensor>

  <keyframe>
    <!-- The arm hanging still and an arrow at the left cannon's muzzle, about to fly. -->
    <key name="launch" qpos="0 0 0 0 0 0.5" qvel="0 0 0 6 4 0"/>
  </keyframe>
</mujoco>
