<?xml version="1.0"?>
<!-- dcra7: a 7-joint arm like the paper's DCRA (Sec. 5): spherical shoulder (j1 z, j2 y, j3 z
     axes meeting at the shoulder centre, 0.30 m above the base plate), elbow j4 (y), spherical
     wrist (j5 z, j6 y, j7 z meeting at the wrist centre). Upper arm 0.55 m, forearm 0.50 m,
     wrist centre to flange 0.15 m: 1.20 m reach from the shoulder, as the paper states.
     q = 0 is the arm pointing straight up.

     The paper gives no masses; these are assumed for a light 7 kg-payload cobot of ~17 kg:
     links as solid cylinders (inertias m(3r^2+L^2)/12 across, m r^2/2 along the axis), each
     drive's mass lumped into the link that carries it. Check of the assumption against the
     paper's peak torques: with the arm horizontal and 7 kg at the flange, the j2 gravity torque
     is 9.81 * (0.15 + 1.40 + 2.40 + 1.26 + 1.10 + 0.58 + 7 * 1.20) = 149 Nm (peak 150 Nm), and
     with the forearm horizontal j4 carries 9.81 * (0.75 + 0.60 + 0.55 + 0.30 + 7 * 0.65)
     = 66 Nm (peak 80 Nm). The payload itself is a config key (robot.payload_kg), not here.

     Collision shapes (what a body can touch; rtdaemon/core/contact_wrench.py identifies the
     contact point on them, sim_bus/generated.py and benchmarks/identification.py place
     contacts on them): cylinders of r 0.04-0.06 m, a cobot's tubes and drive housings, each
     drive housing across the joint it drives where that joint's axis crosses the link (J2,
     J4, J6: along y), every link's shapes stopping short of its neighbours' so no surface
     point lies inside another link. -->
<robot name="dcra7">
  <link name="base"/>
  <joint name="j1" type="revolute">
    <parent link="base"/>
    <child link="link1"/>
    <origin xyz="0 0 0.10" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9" upper="2.9" effort="150" velocity="2.0"/>
  </joint>
  <!-- shoulder housing turned by J1 (carries the J2 drive): cylinder r 0.06 m, 0.20 m -->
  <link name="link1">
    <inertial>
      <origin xyz="0 0 0.1" rpy="0 0 0"/>
      <mass value="4.0"/>
      <inertia ixx="0.0169" ixy="0" ixz="0" iyy="0.0169" iyz="0" izz="0.0072"/>
    </inertial>
    <!-- link1 tube: the shoulder column below the J2 drive -->
    <collision>
      <origin xyz="0 0 0.07" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.14"/></geometry>
    </collision>
    <!-- the J2 drive housing across the column, along J2 (y) -->
    <collision>
      <origin xyz="0 0 0.20" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.06" length="0.16"/></geometry>
    </collision>
  </link>
  <joint name="j2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0 0.20" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.0" upper="2.0" effort="150" velocity="2.0"/>
  </joint>
  <!-- short housing between J2 and J3 (carries the J3 drive): cylinder r 0.05 m, 0.10 m -->
  <link name="link2">
    <inertial>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <mass value="3.0"/>
      <inertia ixx="0.0044" ixy="0" ixz="0" iyy="0.0044" iyz="0" izz="0.0038"/>
    </inertial>
    <!-- the J3 drive housing above J2, clear of the J2 drive (r 0.06 about y) -->
    <collision>
      <origin xyz="0 0 0.10" rpy="0 0 0"/>
      <geometry><cylinder radius="0.05" length="0.08"/></geometry>
    </collision>
  </link>
  <joint name="j3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9" upper="2.9" effort="80" velocity="2.0"/>
  </joint>
  <!-- upper arm tube, 0.55 m, with the J4 drive at its end: COM pulled to 0.35 m -->
  <link name="link3">
    <inertial>
      <origin xyz="0 0 0.35" rpy="0 0 0"/>
      <mass value="4.0"/>
      <inertia ixx="0.1033" ixy="0" ixz="0" iyy="0.1033" iyz="0" izz="0.005"/>
    </inertial>
    <!-- upper arm tube from above the J3 drive to below the J4 drive -->
    <collision>
      <origin xyz="0 0 0.315" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.33"/></geometry>
    </collision>
    <!-- the J4 drive housing at the elbow, along J4 (y) -->
    <collision>
      <origin xyz="0 0 0.55" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.06" length="0.16"/></geometry>
    </collision>
  </link>
  <joint name="j4" type="revolute">
    <parent link="link3"/>
    <child link="link4"/>
    <origin xyz="0 0 0.55" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.6" upper="2.6" effort="80" velocity="2.0"/>
  </joint>
  <!-- forearm tube, 0.50 m, carrying the J5 drive -->
  <link name="link4">
    <inertial>
      <origin xyz="0 0 0.25" rpy="0 0 0"/>
      <mass value="3.0"/>
      <inertia ixx="0.064" ixy="0" ixz="0" iyy="0.064" iyz="0" izz="0.003"/>
    </inertial>
    <!-- forearm tube from clear of the J4 drive to the J5 drive, short of the wrist (r 0.045 m:
         the shipped clamp scenarios' contact points lie on it) -->
    <collision>
      <origin xyz="0 0 0.25" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.38"/></geometry>
    </collision>
  </link>
  <joint name="j5" type="revolute">
    <parent link="link4"/>
    <child link="link5"/>
    <origin xyz="0 0 0.50" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9" upper="2.9" effort="30" velocity="3.0"/>
  </joint>
  <!-- wrist housing at the wrist centre (carries the J6 drive) -->
  <link name="link5">
    <inertial>
      <origin xyz="0 0 0.0" rpy="0 0 0"/>
      <mass value="1.2"/>
      <inertia ixx="0.0015" ixy="0" ixz="0" iyy="0.0015" iyz="0" izz="0.001"/>
    </inertial>
    <!-- the J6 drive housing at the wrist centre, along J6 (y) -->
    <collision>
      <origin xyz="0 0 0" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.05" length="0.12"/></geometry>
    </collision>
  </link>
  <joint name="j6" type="revolute">
    <parent link="link5"/>
    <child link="link6"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.0" upper="2.0" effort="30" velocity="3.0"/>
  </joint>
  <!-- wrist housing carrying the J7 drive -->
  <link name="link6">
    <inertial>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="0.0012" ixy="0" ixz="0" iyy="0.0012" iyz="0" izz="0.0008"/>
    </inertial>
    <!-- the J7 drive housing above the wrist centre, clear of the J6 drive -->
    <collision>
      <origin xyz="0 0 0.08" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.04"/></geometry>
    </collision>
  </link>
  <joint name="j7" type="revolute">
    <parent link="link6"/>
    <child link="link7"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9" upper="2.9" effort="30" velocity="3.0"/>
  </joint>
  <!-- flange with a light tool adapter, 0.15 m from the wrist centre -->
  <link name="link7">
    <inertial>
      <origin xyz="0 0 0.1" rpy="0 0 0"/>
      <mass value="0.5"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/>
    </inertial>
    <!-- tool flange and adapter up to the flange face -->
    <collision>
      <origin xyz="0 0 0.13" rpy="0 0 0"/>
      <geometry><cylinder radius="0.04" length="0.04"/></geometry>
    </collision>
  </link>
  <link name="flange"/>
  <joint name="flange_fixed" type="fixed">
    <parent link="link7"/>
    <child link="flange"/>
    <origin xyz="0 0 0.15" rpy="0 0 0"/>
  </joint>
</robot>
