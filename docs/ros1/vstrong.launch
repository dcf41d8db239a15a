<?xml version="1.0"?>
<!--
  vstrong's live costmap node (docs/deploy.md).

    ROS_PACKAGE_PATH=$PWD/docs/ros1:$ROS_PACKAGE_PATH roslaunch docs/ros1/vstrong.launch \
        model:=/path/to/run params:=$PWD/docs/ros1/vstrong_params.yaml

  docs/ros1 is a minimal ROS package (vstrong_ros1) whose `vstrong_node` script runs
  `python -m vstrong.ros1` with the repository's venv (or $VSTRONG_PYTHON).
-->
<launch>
  <arg name="params" doc="parameters YAML (see vstrong_params.yaml)"/>
  <arg name="model" default="" doc="checkpoint folder; empty: the YAML's `model`"/>
  <arg name="image" default="" doc="image topic; empty: the YAML's `image_topic`"/>
  <arg name="odom" default="" doc="nav_msgs/Odometry topic; empty: the YAML's `odom_topic`"/>

  <node pkg="vstrong_ros1" type="vstrong_node" name="vstrong" output="screen" required="true"
        args="$(eval '--model ' + arg('model') if arg('model') else '')">
    <rosparam command="load" file="$(arg params)"/>
    <param if="$(eval arg('image') != '')" name="image_topic" value="$(arg image)"/>
    <param if="$(eval arg('odom') != '')" name="odom_topic" value="$(arg odom)"/>
  </node>
</launch>
