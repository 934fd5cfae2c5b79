<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>packcool_trainer</name>
  <version>0.1.0</version>
  <description>PPO, HJB value iteration and HJBPPO training, checkpoints, trainer node.</description>
  <maintainer email="dev@packcool.org">packcool developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>packcool_ros</exec_depend>
  <exec_depend>packcool_sim</exec_depend>
  <exec_depend>packcool_controller</exec_depend>
  <exec_depend>packcool_msgs</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-torch</exec_depend>
  <exec_depend>python3-numba</exec_depend>
  <exec_depend>python3-threadpoolctl</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-tensorboard</exec_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
