<?xml version="1.0"?>
<!-- The paper's two-link planar arm (Sec. V) as a URDF, in the reading of docs/readings.md A1-A3:
     point masses m1 = 0.2 kg at the end of link 1 (l1 = 0.6 m) and m2 = 0.6 kg at the end of link 2
     (l2 = 0.3 m), no rotational inertia, so that
       M = [[v1 + v2 + 2 v3 cos b, v2 + v3 cos b], [v2 + v3 cos b, v2]],  P = [v4 cos a + v5 cos(a+b), v5 cos(a+b)]
     with v1 = (m1+m2) l1^2, v2 = m2 l2^2, v3 = m2 l1 l2, v4 = (m1+m2) g l1, v5 = m2 g l2.
     The arm moves in the x-z plane; both axes are -y, so that a joint angle of 0 is horizontal and a positive
     angle raises the link (height l sin a): with gravity (0, 0, -g) that is the paper's P(q).
     The scenario sets gravity to the paper's 9.8 m/s^2 (config/arm/paper-urdf.yaml). -->
<robot name="paper_two_link">
  <link name="base"/>
  <joint name="alpha" type="revolute">
    <parent link="base"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-6.2" upper="6.2" effort="30" velocity="10"/>
  </joint>
  <link name="link1">
    <inertial>
      <origin xyz="0.6 0 0" rpy="0 0 0"/>
      <mass value="0.2"/>
      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>
    </inertial>
  </link>
  <joint name="beta" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0.6 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-6.2" upper="6.2" effort="30" velocity="10"/>
  </joint>
  <link name="link2">
    <inertial>
      <origin xyz="0.3 0 0" rpy="0 0 0"/>
      <mass value="0.6"/>
      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>
    </inertial>
  </link>
  <joint name="tool_mount" type="fixed">
    <parent link="link2"/>
    <child link="tool0"/>
    <origin xyz="0.3 0 0" rpy="0 0 0"/>
  </joint>
  <link name="tool0"/>
</robot>
