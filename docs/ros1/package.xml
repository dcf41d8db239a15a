<?xml version="1.0"?>
<!-- A minimal ROS package so that roslaunch can start vstrong's node (vstrong.launch). -->
<package format="2">
  <name>vstrong_ros1</name>
  <version>0.0.0</version>
  <description>Launch files and the node script of vstrong's live traversability costmap.</description>
  <maintainer email="vstrong@example.invalid">vstrong</maintainer>
  <license>MIT</license>
  <exec_depend>rospy</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>tf2_msgs</exec_depend>
</package>
