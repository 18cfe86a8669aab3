<!--
  UFACTORY xArm7 with a pen: calligrax's own MJCF, written from UFACTORY's published
  kinematic and dynamic parameters (see README.md in this folder for provenance and the
  BSD-3-Clause notice that covers those numbers). No meshes: the visual geoms are capsules
  (and ellipsoids for the short, fat discs) sized from primitives fitted to the link shapes,
  because mjx.ray, which renders the camera images, has no cylinder.

  Frames: link_base sits at the world origin (the table top, z = 0). The body chain is the
  modified-DH table: body pos = Rx(alpha)(a, 0, d), body quat = Rx(alpha), joint about body z.
  Every arm geom has contype = conaffinity = 0: no self-collisions and no arm-paper contacts;
  only the pen tip (contype 2) touches the paper's contact plane (conaffinity 2).
-->
<mujoco model="xarm7_pen">
  <compiler angle="radian" autolimits="true"/>
  <!-- 2 ms steps, 10 and 10 iterations: the cheaper settings measured change how the learned
       policy writes (docs/decisions.md#physics-step). -->
  <option timestep="0.002" integrator="implicitfast" iterations="10" ls_iterations="10"/>

  <default>
    <default class="xarm7">
      <!-- armature 0.1 as in the menagerie's xarm7.xml (its xarm7_nohand.xml sets none). -->
      <joint type="hinge" axis="0 0 1" armature="0.1" frictionloss="1" range="-6.28319 6.28319"/>
      <general gaintype="fixed" biastype="affine" ctrlrange="-6.28319 6.28319"/>
      <geom contype="0" conaffinity="0" group="0" material="arm_white"/>
      <site size="0.001" rgba="1 0 0 1" group="4"/>
      <default class="size1">
        <joint damping="10"/>
        <general gainprm="1500" biasprm="0 -1500 -150" forcerange="-50 50"/>
      </default>
      <default class="size2">
        <joint damping="5"/>
        <general gainprm="1000" biasprm="0 -1000 -100" forcerange="-30 30"/>
      </default>
      <default class="size3">
        <joint damping="2"/>
        <general gainprm="800" biasprm="0 -800 -80" forcerange="-20 20"/>
      </default>
    </default>
  </default>

  <asset>
    <material name="arm_white" rgba="0.92 0.92 0.92 1"/>
    <material name="arm_gray" rgba="0.753 0.753 0.753 1"/>
    <material name="pen_dark" rgba="0.12 0.12 0.14 1"/>
  </asset>

  <worldbody>
    <body name="link_base" pos="0 0 0" childclass="xarm7">
      <inertial pos="-0.021131 -0.0016302 0.056488" quat="0.696843 0.20176 0.10388 0.680376"
        mass="0.88556" diaginertia="0.00382023 0.00335282 0.00167725"/>
      <geom name="link_base_disc" type="ellipsoid" pos="0 0 0.022" size="0.063 0.063 0.022"/>
      <geom name="link_base_column" type="capsule" fromto="0 0 0.03 0 0 0.1075" size="0.0475"/>
      <geom name="link_base_connector" type="capsule"
        fromto="-0.078 0.013 0.027 -0.071 -0.005 0.026" size="0.0155"/>

      <body name="link1" pos="0 0 0.267" gravcomp="1">
        <inertial pos="-0.0002 0.02905 -0.01233" quat="0.978953 -0.202769 -0.00441617 -0.0227264"
          mass="2.382" diaginertia="0.00569127 0.00533384 0.00293865"/>
        <joint name="joint1" class="size1"/>
        <geom name="link1_column" type="capsule" fromto="0 0 -0.0625 0 0 -0.0015" size="0.049"/>
        <geom name="link1_housing" type="capsule" fromto="0 -0.0065 -0.0015 0 0.026 -0.0015"
          size="0.0495"/>

        <body name="link2" quat="1 -1 0 0" gravcomp="1">
          <inertial pos="0.00022 -0.12856 0.01735" quat="0.50198 0.86483 -0.00778841 0.00483285"
            mass="1.869" diaginertia="0.00959898 0.00937717 0.00201315"/>
          <joint name="joint2" class="size1" range="-2.059 2.0944"/>
          <geom name="link2_upper" type="capsule" fromto="0 -0.109 0 0 -0.112 0.038" size="0.05"/>
          <geom name="link2_cap" type="capsule" fromto="0 -0.109 0.081 0 -0.002 0.086"
            size="0.0495"/>
          <geom name="link2_end" type="ellipsoid" pos="0 -0.166 0" size="0.042 0.026 0.042"/>

          <body name="link3" pos="0 -0.293 0" quat="1 1 0 0" gravcomp="1">
            <inertial pos="0.0466 -0.02463 -0.00768" quat="0.913819 0.289775 0.281481 -0.0416455"
              mass="1.6383" diaginertia="0.00351721 0.00294089 0.00195868"/>
            <joint name="joint3" class="size2"/>
            <geom name="link3_tube" type="capsule" fromto="0.001 0.006 -0.0685 0.005 0.02 -0.0155"
              size="0.043"/>
            <geom name="link3_elbow" type="capsule"
              fromto="0.0521 -0.0255 0.0003 0.0509 0.0265 0.0007" size="0.0425"/>
            <geom name="link3_bulge" type="capsule" fromto="0.016 0.061 -0.037 0.049 0.025 -0.053"
              size="0.012"/>

            <body name="link4" pos="0.0525 0 0" quat="1 1 0 0" gravcomp="1">
              <inertial pos="0.07047 -0.11575 0.012" quat="0.422108 0.852026 -0.126025 0.282832"
                mass="1.7269" diaginertia="0.00657137 0.00647948 0.00186763"/>
              <joint name="joint4" class="size2" range="-0.19198 3.927"/>
              <geom name="link4_fore" type="capsule" fromto="0.077 -0.088 -0.003 0.081 -0.085 0.033"
                size="0.046"/>
              <geom name="link4_cap" type="capsule" fromto="0.077 -0.084 0.073 0 0 0.079"
                size="0.0435"/>
              <geom name="link4_end" type="ellipsoid" pos="0.078 -0.141 0"
                size="0.0425 0.028 0.0425"/>

              <body name="link5" pos="0.0775 -0.3425 0" quat="1 1 0 0" gravcomp="1">
                <inertial pos="-0.00032 0.01604 -0.026"
                  quat="0.999311 -0.0304457 0.000577067 0.0212082"
                  mass="1.3203" diaginertia="0.00534729 0.00499076 0.0013489"/>
                <joint name="joint5" class="size2"/>
                <geom name="link5_tube" type="ellipsoid" pos="-0.001 0.003 -0.1465"
                  size="0.045 0.045 0.0265"/>
                <geom name="link5_bend" type="capsule" fromto="0 0.036 -0.111 -0.001 0.068 -0.045"
                  size="0.039"/>
                <geom name="link5_plate" type="capsule" fromto="0 0.043 -0.001 0 0.048 -0.001"
                  size="0.038"/>

                <body name="link6" quat="1 1 0 0" gravcomp="1">
                  <inertial pos="0.06469 0.03278 0.02141" quat="-0.217672 0.772419 0.16258 0.574069"
                    mass="1.325" diaginertia="0.00245421 0.00221646 0.00107273"/>
                  <joint name="joint6" class="size3" range="-1.69297 3.14159"/>
                  <geom name="link6_j6" type="ellipsoid" pos="0.004 0 0.0265"
                    size="0.0415 0.0415 0.0305"/>
                  <geom name="link6_j7" type="capsule" fromto="0.075 0.003 0.001 0.075 0.031 0.001"
                    size="0.038"/>
                  <geom name="link6_web" type="capsule" fromto="0.048 0.024 0.03 0.048 -0.024 0.03"
                    size="0.018"/>

                  <body name="link7" pos="0.076 0.097 0" quat="1 -1 0 0" gravcomp="1">
                    <inertial pos="0 -0.00677 -0.01098" quat="0.487612 0.512088 -0.512088 0.487612"
                      mass="0.17" diaginertia="0.000132176 9.3e-05 5.85236e-05"/>
                    <joint name="joint7" class="size3"/>
                    <geom name="link7_flange" type="ellipsoid" pos="0 0 -0.0135"
                      size="0.0375 0.0375 0.0135" material="arm_gray"/>
                    <geom name="link7_lug" type="capsule" fromto="0 -0.048 -0.014 0 -0.04 -0.014"
                      size="0.01" material="arm_gray"/>
                    <!-- Flange frame: the flange face, +z away from the arm. -->
                    <site name="flange" pos="0 0 0"/>

                    <!-- The pen holder, 0.12 m along flange +z: a sprung pen holder (20 g
                         sleeve) whose pen slides back along its axis against a spring when
                         it meets the paper, as a pen plotter's sprung pen does. Its `pen_tip`
                         site is where the tip is with the spring relaxed: the pose IK
                         commands and the arm measures; the slide joint's position is the
                         compression the holder's linear encoder reads. -->
                    <body name="pen_holder" pos="0 0 0" gravcomp="1">
                      <inertial pos="0 0 0.04" mass="0.01" diaginertia="6e-06 6e-06 1e-07"/>
                      <geom name="pen_barrel" type="capsule" fromto="0 0 0.005 0 0 0.09"
                        size="0.005" material="pen_dark"/>
                      <!-- Rx(180 deg): z points from the tip back up the pen. -->
                      <site name="pen_tip" pos="0 0 0.12" quat="0 1 0 0"/>
                      <!-- The pen: 10 g on a slide along flange -z (positive = pushed into
                           the holder), 6 mm travel from its stop, spring 250 N/m, damping
                           4.5 N s/m (critical for 20 g; docs/decisions.md#compliant-pen). -->
                      <body name="pen" pos="0 0 0" gravcomp="1">
                        <joint name="pen_slide" type="slide" axis="0 0 -1" range="0 0.006"
                          stiffness="250" springref="0" damping="4.5" armature="0.01"
                          frictionloss="0"/>
                        <inertial pos="0 0 0.1" mass="0.01" diaginertia="2e-06 2e-06 1e-07"/>
                        <geom name="pen_shaft" type="capsule" fromto="0 0 0.09 0 0 0.111"
                          size="0.003" material="pen_dark"/>
                        <geom name="pen_nib" type="capsule" fromto="0 0 0.112 0 0 0.1175"
                          size="0.0015" material="pen_dark"/>
                        <!-- The only colliding geom of the arm: its bottom is at z = 0.12. The
                             paper's contact plane has priority, so its condim/solref/solimp
                             rule. -->
                        <geom name="pen_tip" type="sphere" pos="0 0 0.119" size="0.001"
                          material="pen_dark" contype="2" conaffinity="0" condim="1"/>
                        <!-- The tip itself, where the ink is: `pen_tip` moved up the pen by the
                             compression. -->
                        <site name="pen_nib" pos="0 0 0.12" quat="0 1 0 0"/>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <general name="act1" class="size1" joint="joint1"/>
    <general name="act2" class="size1" joint="joint2" ctrlrange="-2.059 2.0944"/>
    <general name="act3" class="size2" joint="joint3"/>
    <general name="act4" class="size2" joint="joint4" ctrlrange="-0.19198 3.927"/>
    <general name="act5" class="size2" joint="joint5"/>
    <general name="act6" class="size3" joint="joint6" ctrlrange="-1.69297 3.14159"/>
    <general name="act7" class="size3" joint="joint7"/>
  </actuator>

  <keyframe>
    <key name="home" qpos="0 -0.247 0 0.909 0 1.15644 0 0" ctrl="0 -0.247 0 0.909 0 1.15644 0"/>
  </keyframe>
</mujoco>
