<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>diffdesign_msgs</name>
  <version>0.1.0</version>
  <description>
    Messages, services and actions of diffdesign_ros: design batches, energy batches,
    the Simulate and Evaluate services and the Optimize action. These .msg/.srv/.action
    files are the single schema source: rclpy uses the built package, bag writing and
    reading use the same files through rosbags' type store.
  </description>
  <maintainer email="diffdesign@example.com">diffdesign maintainers</maintainer>
  <license>Apache-2.0</license>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>

  <depend>std_msgs</depend>
  <!-- actions: goal ids, status and cancel types (rosidl_generate_interfaces adds it in CMake) -->
  <depend>action_msgs</depend>

  <exec_depend>rosidl_default_runtime</exec_depend>

  <member_of_group>rosidl_interface_packages</member_of_group>

  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
