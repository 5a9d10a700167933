<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>beatup</name>
  <version>0.1.0</version>
  <description>
    Simulation and real-time control of the beat-up mechanism of a narrow loom:
    a simulated loom node (beater dynamics with the impulse-momentum impact law of
    Raji et al.) and a controller node that plans jerk-limited Dwell-Rise-Return-Dwell
    motion with Ruckig and tracks it with feedback designed with python-control.
  </description>
  <maintainer email="beatup-maintainers@textile-controls.org">beatup maintainers</maintainer>
  <license>Apache-2.0</license>

  <buildtool_depend>ament_python</buildtool_depend>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <!-- No rosdep keys exist for these PyPI packages: the rosdep key `ruckig` is the C++
       library without its Python bindings, and python-control has no key at all.
       Install them with `pip install -r requirements/base.txt` (the same pins as setup.py):
       ruckig (PyPI: ruckig), python-control (PyPI: control), rosbags (PyPI: rosbags). -->

  <test_depend>python3-pytest</test_depend>
  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
