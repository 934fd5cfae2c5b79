<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>packcool_sim</name>
  <version>0.1.0</version>
  <description>Battery-pack cooling plant: PDE model, batched stepper, gymnasium envs, simulator node.</description>
  <maintainer email="dev@packcool.org">packcool developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>packcool_ros</exec_depend>
  <exec_depend>packcool_msgs</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-numba</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-gymnasium</exec_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
