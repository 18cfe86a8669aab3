<!--
  calligrax scene: the xArm7 with its pen (xarm7.xml), a table whose top is z = 0, a 0.15 m
  square sheet of paper centred at (0.42, 0) and a fixed overview camera.
  World: link_base at the origin, +x forward from the robot, +z up.
-->
<mujoco model="calligrax_scene">
  <include file="xarm7.xml"/>

  <statistic center="0.3 0 0.2" extent="0.8"/>

  <visual>
    <headlight ambient="0.3 0.3 0.3" diffuse="0.4 0.4 0.4" specular="0 0 0"/>
    <global offwidth="640" offheight="640"/>
  </visual>

  <asset>
    <material name="table_gray" rgba="0.45 0.45 0.47 1"/>
    <material name="paper_white" rgba="1 1 1 1"/>
  </asset>

  <worldbody>
    <light name="sun" type="directional" pos="0 0 1.5" dir="0.2822 0.1881 -0.9407"
      diffuse="0.8 0.8 0.8" specular="0.1 0.1 0.1" castshadow="false"/>

    <!-- Table top at z = 0; purely visual. -->
    <geom name="table" type="box" pos="0.25 0 -0.02" size="0.5 0.5 0.02" material="table_gray"
      contype="0" conaffinity="0"/>

    <!-- The body origin is the centre of the sheet's top surface. -->
    <body name="paper" pos="0.42 0 0.0005">
      <geom name="paper" type="box" pos="0 0 -0.0005" size="0.075 0.075 0.0005"
        material="paper_white" contype="0" conaffinity="0"/>
      <!-- The pen tip's contact surface (conaffinity 2 meets the tip's contype 2). Invisible:
           alpha 0 without a material, which mjx.ray and the renderer skip, and group 3.
           priority 1 makes its condim/solref/solimp those of the contact. Firm, as paper on a
           table is: the pen's spring, not the paper, takes up the press (a 1.5 mm press
           compresses the spring 1.5 mm and sinks the tip under 0.05 mm into the contact).
           Frictionless: condim 3 would tie the normal compliance to the friction. -->
      <geom name="paper_contact" type="plane" size="0.075 0.075 0.01" rgba="0 0 0 0" group="3"
        contype="0" conaffinity="2" priority="1" condim="1" solref="0.004 1"
        solimp="0.95 0.99 0.001"/>
    </body>

    <!-- Behind-above the sheet on the robot's right (elevation 45 deg, azimuth 45 deg), 0.27 m
         from its centre, aimed at it; image up = world +x, image right = world -y, so the
         character reads upright. The sheet spans about pixels 6-58 of a 64x64 image. -->
    <camera name="overview" pos="0.29 -0.13 0.184" fovy="45"
      xyaxes="0 -0.81598 -0.57808 0.86575 -0.28931 0.40838"/>
  </worldbody>
</mujoco>
