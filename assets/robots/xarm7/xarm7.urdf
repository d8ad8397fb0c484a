<?xml version="1.0"?>
<!--
  UFactory xArm 7 with the xArm Gripper, authored for h2r from the numbers in shared/xarm7_facts.md
  (joint chain R2-kin/R2-urdf, default inertial set R2-inert "xarm7_type7_HT_BR2", gripper R2-grip and
  DOC-grip). Visual and collision geometry are primitives of xArm proportions, not the vendor meshes.

  The gripper is modelled as a parallel-jaw gripper: two prismatic fingers whose coordinate 0 is the
  fully open jaw (84 mm between the pad faces, DOC-grip) and 0.042 m is closed; the right finger mimics
  the left. Effort 30 N is the gripper's maximum clamping force (DOC-grip). link_tcp is 0.172 m from the
  gripper base (R2-grip), at the fingertips.
-->
<robot name="xarm7">
  <material name="xarm_white"><color rgba="0.90 0.90 0.88 1"/></material>
  <material name="xarm_grey"><color rgba="0.55 0.56 0.58 1"/></material>
  <material name="xarm_black"><color rgba="0.12 0.12 0.13 1"/></material>
  <material name="pad_rubber"><color rgba="0.20 0.22 0.25 1"/></material>

  <link name="link_base">
    <inertial>
      <origin xyz="-0.021131 -0.0016302 0.056488" rpy="0 0 0"/>
      <mass value="0.88556"/>
      <inertia ixx="0.0030595" ixy="0.00012259" ixz="-0.00062705" iyy="0.0037783" iyz="0.00027023" izz="0.0020125"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.08" rpy="0 0 0"/>
      <geometry><cylinder radius="0.063" length="0.16"/></geometry>
      <material name="xarm_white"/>
    </visual>
    <visual>
      <origin xyz="0 0 0.005" rpy="0 0 0"/>
      <geometry><cylinder radius="0.068" length="0.01"/></geometry>
      <material name="xarm_grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.08" rpy="0 0 0"/>
      <geometry><cylinder radius="0.063" length="0.16"/></geometry>
    </collision>
  </link>

  <link name="link1">
    <inertial>
      <origin xyz="-0.0002 0.02905 -0.01233" rpy="0 0 0"/>
      <mass value="2.382"/>
      <inertia ixx="0.0056905" ixy="-1.579e-05" ixz="5.125e-06" iyy="0.0049566" iyz="-0.000873378" izz="0.003316654"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.054" rpy="0 0 0"/>
      <geometry><cylinder radius="0.055" length="0.108"/></geometry>
      <material name="xarm_white"/>
    </visual>
    <visual>
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.056" length="0.12"/></geometry>
      <material name="xarm_grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 -0.03" rpy="0 0 0"/>
      <geometry><cylinder radius="0.056" length="0.12"/></geometry>
    </collision>
  </link>

  <link name="link2">
    <inertial>
      <origin xyz="0.00022 -0.12856 0.01735" rpy="0 0 0"/>
      <mass value="1.869"/>
      <inertia ixx="0.0095989" ixy="1.541e-06" ixz="5.56e-06" iyy="0.00382472" iyz="-0.00317156" izz="0.007565669"/>
    </inertial>
    <visual>
      <origin xyz="0 -0.1465 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.046" length="0.22"/></geometry>
      <material name="xarm_white"/>
    </visual>
    <collision>
      <origin xyz="0 -0.1465 0" rpy="1.5707963267948966 0 0"/>
      <geometry><capsule radius="0.046" length="0.18"/></geometry>
    </collision>
  </link>

  <link name="link3">
    <inertial>
      <origin xyz="0.0466 -0.02463 -0.00768" rpy="0 0 0"/>
      <mass value="1.6383"/>
      <inertia ixx="0.00310955" ixy="0.00030837" ixz="-0.00058453" iyy="0.00264483" iyz="0.000338893" izz="0.0026624"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.047" length="0.11"/></geometry>
      <material name="xarm_grey"/>
    </visual>
    <visual>
      <origin xyz="0.03 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.044" length="0.06"/></geometry>
      <material name="xarm_white"/>
    </visual>
    <collision>
      <origin xyz="0.02 0 0" rpy="0 0 0"/>
      <geometry><sphere radius="0.05"/></geometry>
    </collision>
  </link>

  <link name="link4">
    <inertial>
      <origin xyz="0.07047 -0.11575 0.012" rpy="0 0 0"/>
      <mass value="1.7269"/>
      <inertia ixx="0.005889" ixy="0.00137112" ixz="0.00088143" iyy="0.00359703" iyz="-0.001762155" izz="0.00543244"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.046" length="0.1"/></geometry>
      <material name="xarm_grey"/>
    </visual>
    <visual>
      <origin xyz="0.0775 -0.18 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.04" length="0.25"/></geometry>
      <material name="xarm_white"/>
    </visual>
    <visual>
      <origin xyz="0.04 -0.04 0" rpy="0 0 0.785398"/>
      <geometry><box size="0.06 0.09 0.07"/></geometry>
      <material name="xarm_white"/>
    </visual>
    <collision>
      <origin xyz="0.0775 -0.19 0" rpy="1.5707963267948966 0 0"/>
      <geometry><capsule radius="0.04" length="0.2"/></geometry>
    </collision>
  </link>

  <link name="link5">
    <inertial>
      <origin xyz="-0.00032 0.01604 -0.026" rpy="0 0 0"/>
      <mass value="1.3203"/>
      <inertia ixx="0.00534665" ixy="1.5117e-05" ixz="-3.69e-07" iyy="0.0049779" iyz="-0.00022132" izz="0.0013624"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.042" length="0.09"/></geometry>
      <material name="xarm_grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><sphere radius="0.045"/></geometry>
    </collision>
  </link>

  <link name="link6">
    <inertial>
      <origin xyz="0.06469 0.03278 0.02141" rpy="0 0 0"/>
      <mass value="1.325"/>
      <inertia ixx="0.0014745" ixy="-0.000488" ixz="0.0002953" iyy="0.0019037" iyz="0.00014749" izz="0.0023652"/>
    </inertial>
    <visual>
      <origin xyz="0.038 0.0485 0" rpy="1.5707963267948966 0 -0.665"/>
      <geometry><cylinder radius="0.04" length="0.1"/></geometry>
      <material name="xarm_white"/>
    </visual>
    <visual>
      <origin xyz="0.076 0.06 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.041" length="0.08"/></geometry>
      <material name="xarm_grey"/>
    </visual>
    <collision>
      <origin xyz="0.045 0.055 0" rpy="1.5707963267948966 0 -0.665"/>
      <geometry><capsule radius="0.04" length="0.07"/></geometry>
    </collision>
  </link>

  <link name="link7">
    <inertial>
      <origin xyz="0 -0.00677 -0.01098" rpy="0 0 0"/>
      <mass value="0.17"/>
      <inertia ixx="9.3e-05" ixy="0" ixz="0" iyy="5.87e-05" iyz="-3.6e-06" izz="0.000132"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.012" rpy="0 0 0"/>
      <geometry><cylinder radius="0.04" length="0.024"/></geometry>
      <material name="xarm_black"/>
    </visual>
    <collision>
      <origin xyz="0 0 -0.012" rpy="0 0 0"/>
      <geometry><cylinder radius="0.04" length="0.024"/></geometry>
    </collision>
  </link>

  <link name="xarm_gripper_base_link">
    <inertial>
      <origin xyz="-0.00065489 -0.0018497 0.048028" rpy="0 0 0"/>
      <mass value="0.54156"/>
      <inertia ixx="0.00047106" ixy="3.9292e-07" ixz="2.6537e-06" iyy="0.00033072" iyz="-1.0975e-05" izz="0.00025642"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.035" rpy="0 0 0"/>
      <geometry><cylinder radius="0.037" length="0.07"/></geometry>
      <material name="xarm_white"/>
    </visual>
    <visual>
      <origin xyz="0 0 0.09" rpy="0 0 0"/>
      <geometry><box size="0.05 0.115 0.04"/></geometry>
      <material name="xarm_grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.035" rpy="0 0 0"/>
      <geometry><cylinder radius="0.037" length="0.07"/></geometry>
    </collision>
    <collision>
      <origin xyz="0 0 0.09" rpy="0 0 0"/>
      <geometry><box size="0.05 0.115 0.04"/></geometry>
    </collision>
  </link>

  <!-- Fingers: each carries the finger knuckle masses of R2-grip lumped (outer + inner knuckle + finger =
       0.104935 kg). The finger is a blade whose inner face at coordinate 0 lies 42 mm from the centre line. -->
  <link name="left_finger">
    <inertial>
      <origin xyz="0 0.047 0.13" rpy="0 0 0"/>
      <mass value="0.104935"/>
      <inertia ixx="4.3e-05" ixy="0" ixz="0" iyy="3.9e-05" iyz="0" izz="8.0e-06"/>
    </inertial>
    <visual>
      <origin xyz="0 0.048 0.126" rpy="0 0 0"/>
      <geometry><box size="0.022 0.012 0.092"/></geometry>
      <material name="xarm_black"/>
    </visual>
    <visual>
      <origin xyz="0 0.0435 0.1495" rpy="0 0 0"/>
      <geometry><box size="0.02 0.003 0.045"/></geometry>
      <material name="pad_rubber"/>
    </visual>
    <collision name="left_pad">
      <origin xyz="0 0.047 0.1495" rpy="0 0 0"/>
      <geometry><box size="0.02 0.01 0.045"/></geometry>
    </collision>
  </link>

  <link name="right_finger">
    <inertial>
      <origin xyz="0 -0.047 0.13" rpy="0 0 0"/>
      <mass value="0.104935"/>
      <inertia ixx="4.3e-05" ixy="0" ixz="0" iyy="3.9e-05" iyz="0" izz="8.0e-06"/>
    </inertial>
    <visual>
      <origin xyz="0 -0.048 0.126" rpy="0 0 0"/>
      <geometry><box size="0.022 0.012 0.092"/></geometry>
      <material name="xarm_black"/>
    </visual>
    <visual>
      <origin xyz="0 -0.0435 0.1495" rpy="0 0 0"/>
      <geometry><box size="0.02 0.003 0.045"/></geometry>
      <material name="pad_rubber"/>
    </visual>
    <collision name="right_pad">
      <origin xyz="0 -0.047 0.1495" rpy="0 0 0"/>
      <geometry><box size="0.02 0.01 0.045"/></geometry>
    </collision>
  </link>

  <link name="link_tcp"/>

  <joint name="joint1" type="revolute">
    <parent link="link_base"/><child link="link1"/>
    <origin xyz="0 0 0.267" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="50" velocity="3.14"/>
    <dynamics damping="10" friction="1"/>
  </joint>
  <joint name="joint2" type="revolute">
    <parent link="link1"/><child link="link2"/>
    <origin xyz="0 0 0" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.059" upper="2.0944" effort="50" velocity="3.14"/>
    <dynamics damping="10" friction="1"/>
  </joint>
  <joint name="joint3" type="revolute">
    <parent link="link2"/><child link="link3"/>
    <origin xyz="0 -0.293 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="30" velocity="3.14"/>
    <dynamics damping="5" friction="1"/>
  </joint>
  <joint name="joint4" type="revolute">
    <parent link="link3"/><child link="link4"/>
    <origin xyz="0.0525 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.19198" upper="3.927" effort="30" velocity="3.14"/>
    <dynamics damping="5" friction="1"/>
  </joint>
  <joint name="joint5" type="revolute">
    <parent link="link4"/><child link="link5"/>
    <origin xyz="0.0775 -0.3425 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="30" velocity="3.14"/>
    <dynamics damping="5" friction="1"/>
  </joint>
  <joint name="joint6" type="revolute">
    <parent link="link5"/><child link="link6"/>
    <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.69297" upper="3.141592653589793" effort="20" velocity="3.14"/>
    <dynamics damping="2" friction="1"/>
  </joint>
  <joint name="joint7" type="revolute">
    <parent link="link6"/><child link="link7"/>
    <origin xyz="0.076 0.097 0" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="20" velocity="3.14"/>
    <dynamics damping="2" friction="1"/>
  </joint>
  <joint name="gripper_fix" type="fixed">
    <parent link="link7"/><child link="xarm_gripper_base_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
  <joint name="left_finger_joint" type="prismatic">
    <parent link="xarm_gripper_base_link"/><child link="left_finger"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="0" upper="0.042" effort="30" velocity="0.1"/>
  </joint>
  <joint name="right_finger_joint" type="prismatic">
    <parent link="xarm_gripper_base_link"/><child link="right_finger"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="0" upper="0.042" effort="30" velocity="0.1"/>
    <mimic joint="left_finger_joint" multiplier="1" offset="0"/>
  </joint>
  <joint name="joint_tcp" type="fixed">
    <parent link="xarm_gripper_base_link"/><child link="link_tcp"/>
    <origin xyz="0 0 0.172" rpy="0 0 0"/>
  </joint>
</robot>
