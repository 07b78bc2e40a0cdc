<?xml version="1.0"?>
<!-- A generic 6-DoF arm (about 0.95 m reach from the shoulder) for the simulator and the tests: yaw at the base,
     three pitch joints (shoulder, elbow, wrist), wrist roll, wrist pitch; the tool frame is the
     gripper's tool centre point 0.12 m past the flange. Written for matchingd; limits in the
     style of common 6-DoF cobots (±2π but the elbow and shoulder), not a vendor's. -->
<robot name="generic6">
  <link name="base_link"/>
  <link name="shoulder_link"/>
  <link name="upper_arm_link"/>
  <link name="forearm_link"/>
  <link name="wrist1_link"/>
  <link name="wrist2_link"/>
  <link name="flange"/>
  <link name="tool0"/>
  <joint name="shoulder_pan" type="revolute">
    <parent link="base_link"/><child link="shoulder_link"/>
    <origin xyz="0 0 0.15" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-6.28" upper="6.28" effort="150" velocity="2.0"/>
  </joint>
  <joint name="shoulder_lift" type="revolute">
    <parent link="shoulder_link"/><child link="upper_arm_link"/>
    <origin xyz="0 0 0.10" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-3.1" upper="3.1" effort="150" velocity="2.0"/>
  </joint>
  <joint name="elbow" type="revolute">
    <parent link="upper_arm_link"/><child link="forearm_link"/>
    <origin xyz="0 0 0.45" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2.9" upper="2.9" effort="150" velocity="2.5"/>
  </joint>
  <joint name="wrist_pitch" type="revolute">
    <parent link="forearm_link"/><child link="wrist1_link"/>
    <origin xyz="0 0 0.42" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-6.28" upper="6.28" effort="28" velocity="3.0"/>
  </joint>
  <joint name="wrist_roll" type="revolute">
    <parent link="wrist1_link"/><child link="wrist2_link"/>
    <origin xyz="0 0 0.08" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-6.28" upper="6.28" effort="28" velocity="3.0"/>
  </joint>
  <joint name="wrist_yaw" type="revolute">
    <parent link="wrist2_link"/><child link="flange"/>
    <origin xyz="0 0 0.06" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-6.28" upper="6.28" effort="28" velocity="3.0"/>
  </joint>
  <joint name="tool" type="fixed">
    <parent link="flange"/><child link="tool0"/>
    <origin xyz="0 0 0.12" rpy="0 0 0"/>
  </joint>
</robot>
