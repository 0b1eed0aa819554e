<?xml version="1.0"?>
<!--
  diffbot: a small TurtleBot3-Burger-like differential-drive robot for pimbot_rl's
  BulletEscapeRoomEnv (pimbot_rl/envs/bullet_room.py).

  Frame: base_link origin on the wheel axle, x forward, y left, z up.
  * chassis: cylinder r = 0.09 m, h = 0.12 m, 0.80 kg; with the wheels the robot weighs
    1.0 kg (TurtleBot3 Burger: 1 kg, 0.14 m wide)
  * two driven wheels: r = 0.033 m, 0.018 m wide, 0.10 kg each (wheel, hub and tyre), track
    0.16 m (Burger: r = 0.033 m, track 0.160 m); continuous joints about +y, so a positive
    joint velocity drives the robot forward; effort limit 0.3 N m, velocity limit 15 rad/s
  * two frictionless ball casters (front and back), r = 0.0165 m, so the robot cannot tip
  Inertias are those of the solid primitives, except the wheels' spin inertia (izz), which
  includes the inertia of the gear motor reflected through its gearbox (~rotor inertia x
  258^2 for a Dynamixel XL430): 1e-3 kg m^2 (ixx = iyy = 5e-4 so that the tensor stays
  physical, which Bullet checks). Besides being realistic this keeps Bullet's iterative
  solver well conditioned: with a bare 0.03 kg wheel a parked robot creeps and spins.
  Load with pybullet.URDF_USE_INERTIA_FROM_FILE so that these inertias are used.
-->
<robot name="diffbot">
  <material name="body"><color rgba="0.15 0.35 0.85 1"/></material>
  <material name="wheel"><color rgba="0.1 0.1 0.1 1"/></material>
  <material name="caster"><color rgba="0.6 0.6 0.6 1"/></material>
  <material name="marker"><color rgba="1.0 0.85 0.1 1"/></material>

  <link name="base_link">
    <contact>
      <lateral_friction value="0.2"/>
      <rolling_friction value="0.0"/>
      <spinning_friction value="0.0"/>
    </contact>
    <inertial>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <mass value="0.80"/>
      <inertia ixx="0.00258" ixy="0" ixz="0" iyy="0.00258" iyz="0" izz="0.00324"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <geometry><cylinder radius="0.09" length="0.12"/></geometry>
      <material name="body"/>
    </visual>
    <visual>
      <!-- heading marker on the top plate, pointing forward -->
      <origin xyz="0.05 0 0.112" rpy="0 0 0"/>
      <geometry><box size="0.06 0.02 0.005"/></geometry>
      <material name="marker"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <geometry><cylinder radius="0.09" length="0.12"/></geometry>
    </collision>
  </link>

  <link name="left_wheel">
    <contact>
      <lateral_friction value="1.0"/>
      <rolling_friction value="0.0"/>
      <spinning_friction value="0.0"/>
    </contact>
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.10"/>
      <inertia ixx="5.0e-4" ixy="0" ixz="0" iyy="5.0e-4" iyz="0" izz="1.0e-3"/>
    </inertial>
    <visual>
      <geometry><cylinder radius="0.033" length="0.018"/></geometry>
      <material name="wheel"/>
    </visual>
    <collision>
      <geometry><cylinder radius="0.033" length="0.018"/></geometry>
    </collision>
  </link>

  <link name="right_wheel">
    <contact>
      <lateral_friction value="1.0"/>
      <rolling_friction value="0.0"/>
      <spinning_friction value="0.0"/>
    </contact>
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.10"/>
      <inertia ixx="5.0e-4" ixy="0" ixz="0" iyy="5.0e-4" iyz="0" izz="1.0e-3"/>
    </inertial>
    <visual>
      <geometry><cylinder radius="0.033" length="0.018"/></geometry>
      <material name="wheel"/>
    </visual>
    <collision>
      <geometry><cylinder radius="0.033" length="0.018"/></geometry>
    </collision>
  </link>

  <link name="front_caster">
    <contact>
      <lateral_friction value="0.0"/>
      <rolling_friction value="0.0"/>
      <spinning_friction value="0.0"/>
    </contact>
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.005"/>
      <inertia ixx="5.4e-7" ixy="0" ixz="0" iyy="5.4e-7" iyz="0" izz="5.4e-7"/>
    </inertial>
    <visual>
      <geometry><sphere radius="0.0165"/></geometry>
      <material name="caster"/>
    </visual>
    <collision>
      <geometry><sphere radius="0.0165"/></geometry>
    </collision>
  </link>

  <link name="rear_caster">
    <contact>
      <lateral_friction value="0.0"/>
      <rolling_friction value="0.0"/>
      <spinning_friction value="0.0"/>
    </contact>
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.005"/>
      <inertia ixx="5.4e-7" ixy="0" ixz="0" iyy="5.4e-7" iyz="0" izz="5.4e-7"/>
    </inertial>
    <visual>
      <geometry><sphere radius="0.0165"/></geometry>
      <material name="caster"/>
    </visual>
    <collision>
      <geometry><sphere radius="0.0165"/></geometry>
    </collision>
  </link>

  <!-- rpy -90 deg about x turns the wheel cylinder's z axis onto the robot's +y axis -->
  <joint name="left_wheel_joint" type="continuous">
    <parent link="base_link"/>
    <child link="left_wheel"/>
    <origin xyz="0 0.08 0" rpy="-1.5707963 0 0"/>
    <axis xyz="0 0 1"/>
    <limit effort="0.3" velocity="15.0"/>
    <dynamics damping="0.0" friction="0.0"/>
  </joint>

  <joint name="right_wheel_joint" type="continuous">
    <parent link="base_link"/>
    <child link="right_wheel"/>
    <origin xyz="0 -0.08 0" rpy="-1.5707963 0 0"/>
    <axis xyz="0 0 1"/>
    <limit effort="0.3" velocity="15.0"/>
    <dynamics damping="0.0" friction="0.0"/>
  </joint>

  <joint name="front_caster_joint" type="fixed">
    <parent link="base_link"/>
    <child link="front_caster"/>
    <origin xyz="0.065 0 -0.0165" rpy="0 0 0"/>
  </joint>

  <joint name="rear_caster_joint" type="fixed">
    <parent link="base_link"/>
    <child link="rear_caster"/>
    <origin xyz="-0.065 0 -0.0165" rpy="0 0 0"/>
  </joint>
</robot>
