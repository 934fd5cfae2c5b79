<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>packcool_bag</name>
  <version>0.1.0</version>
  <description>MCAP recorder node and bag replay and analysis tools.</description>
  <maintainer email="dev@packcool.org">packcool developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>packcool_ros</exec_depend>
  <exec_depend>packcool_sim</exec_depend>
  <exec_depend>packcool_msgs</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-mcap</exec_depend>
  <exec_depend>python3-mcap-ros2-support</exec_depend>
  <exec_depend>python3-rosbags</exec_depend>
  <exec_depend>python3-pyarrow</exec_depend>
  <exec_depend>python3-pandas</exec_depend>
  <exec_depend>foxglove-sdk</exec_depend>
  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-websockets</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
