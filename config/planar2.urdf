<?xml version="1.0"?>
<!-- The paper's Sec. 4 planar 2-DOF arm (eq. 32-33): two massless rods of 0.4 m with point
     masses of 3.1 kg and 2.1 kg at their ends. Both joints turn about z; the arm moves in the
     x-y plane, which is vertical because planar2.yaml puts gravity along -y. q = 0 is the
     fully extended arm along +x. Point masses get a tiny rotational inertia (1e-6 kg m^2) only
     so that every inertia is positive definite; it changes M by < 1e-5 relative. Limits
     +/-3.1416 rad (pi to four places, as planar2.yaml states them: a config is refused when
     it is wider than its URDF); effort and velocity are planar2.yaml's assumed drives. -->
<robot name="planar2">
  <link name="base"/>
  <joint name="j1" type="revolute">
    <parent link="base"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.1416" upper="3.1416" effort="150" velocity="5"/>
  </joint>
  <link name="link1">
    <inertial>
      <origin xyz="0.4 0 0" rpy="0 0 0"/>
      <mass value="3.1"/>
      <inertia ixx="1e-6" ixy="0" ixz="0" iyy="1e-6" iyz="0" izz="1e-6"/>
    </inertial>
  </link>
  <joint name="j2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0.4 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.1416" upper="3.1416" effort="80" velocity="5"/>
  </joint>
  <link name="link2">
    <inertial>
      <origin xyz="0.4 0 0" rpy="0 0 0"/>
      <mass value="2.1"/>
      <inertia ixx="1e-6" ixy="0" ixz="0" iyy="1e-6" iyz="0" izz="1e-6"/>
    </inertial>
  </link>
  <link name="tool"/>
  <joint name="tool_fixed" type="fixed">
    <parent link="link2"/>
    <child link="tool"/>
    <origin xyz="0.4 0 0" rpy="0 0 0"/>
  </joint>
</robot>
