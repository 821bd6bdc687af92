<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>diffdesign_ros</name>
  <version>0.1.0</version>
  <description>
    Diffusion generative inverse design of fluid-shaping tools (Vlastelica et al., 2023):
    a ground-truth 2D MLS-MPM water simulator, a learned graph-network simulator,
    diffusion sampling with energy guidance, and CEM/Adam baselines, served by ROS 2 nodes.
  </description>
  <maintainer email="diffdesign@example.com">diffdesign maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>diffdesign_msgs</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>action_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-pil</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-pytorch-pip</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <!-- warp-lang, taichi, rosbags, mcap, mcap-ros2-support have no rosdep keys:
       pip install -r requirements.txt (see Makefile). -->

  <test_depend>ament_copyright</test_depend>
  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
