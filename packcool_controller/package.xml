<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>packcool_controller</name>
  <version>0.1.0</version>
  <description>Pack-cooling policies (HJBPPO, HJB-greedy, PPO, constant, PI), evaluation, controller node.</description>
  <maintainer email="dev@packcool.org">packcool developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>packcool_ros</exec_depend>
  <exec_depend>packcool_sim</exec_depend>
  <exec_depend>packcool_msgs</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-torch</exec_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
