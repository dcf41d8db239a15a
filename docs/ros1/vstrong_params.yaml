# vstrong ROS 1 node: parameters for a typical ground robot with one forward RGB camera.
# Load it with `vstrong ros1 --params docs/ros1/vstrong_params.yaml`, or as the node's
# private parameters (vstrong.launch does that with <rosparam>). Every key is optional
# except `model`; unknown keys are errors. Later sources win: this file < the node's
# private ROS parameters < command-line flags.

model: /opt/vstrong/runs/vstrong          # checkpoint (run) folder of the trained model

# Inputs
image_topic: /camera/color/image_raw      # sensor_msgs/Image; end in /compressed for JPEG/PNG
camera_info_topic: /camera/color/camera_info
pose_source: odom                         # odom: nav_msgs/Odometry; tf: /tf odom -> base_link
odom_topic: /odometry/filtered

# Several cameras fused into the one costmap (docs/deploy.md "Several cameras"): with a
# `cameras` list the one-camera keys image_topic, camera_info_topic, cost_image_topic,
# T_base_camera and ego_mask are not used. Each camera: name, image_topic, and optionally
# camera_info_topic (default: beside the image), cost_image_topic (default:
# /vstrong/<name>/cost_image), T_base_camera (default: from tf to its camera_info frame)
# and ego_mask.
# cameras:
#   - name: front
#     image_topic: /front/color/image_raw
#     ego_mask: /opt/vstrong/front_hood.png
#   - name: rear
#     image_topic: /rear/color/image_raw

# Outputs
costmap_topic: /vstrong/costmap           # nav_msgs/OccupancyGrid in runtime.odom_frame
cost_image_topic: /vstrong/cost_image     # sensor_msgs/Image 32FC1, camera frame, NaN unknown
uncertainty_topic: /vstrong/uncertainty   # nav_msgs/OccupancyGrid on the costmap's grid:
                                          # round(100 u), 1 = unfamiliar, -1 unknown; only
                                          # for a model with a feature memory

# Extrinsics: the camera optical frame (z forward, x right, y down) in base_link, 4x4.
# Leave it out to look it up once from /tf_static (+ /tf) between runtime.base_frame
# and camera_info's header.frame_id; here: 0.3 m forward, 1.2 m up, pitched 15 deg down.
T_base_camera:
  - [0.0, -0.258819, 0.965926, 0.3]
  - [-1.0, 0.0, 0.0, 0.0]
  - [0.0, -0.965926, -0.258819, 1.2]
  - [0.0, 0.0, 0.0, 1.0]
tf_wait_s: 30.0                           # how long to wait for that tf lookup

device: cpu                               # or cuda
autocast: false                           # bf16 (GPUs, CPUs with AVX-512 / AMX)
backend: auto                             # encoder: auto (openvino if installed), torch, openvino
log_every_s: 5.0                          # latency and skip counters, at most this often

runtime:
  odom_frame: odom                        # REP 105
  base_frame: base_link
  max_pose_gap_s: 0.25                    # frames without odometry this close are skipped
  # max_rate_hz: 10.0                     # process at most this many frames/s (default: all)
  decay: 1.0                              # rolling fusion: 1 = running mean, < 1 favours new
  ground_z: 0.0                           # ground height in base_link for flat-ground depth
  costmap:
    extent_x: 40.0                        # metres; the robot sits at the centre
    extent_y: 40.0
    resolution: 0.2                       # metres per cell
    max_range: 30.0                       # pixels further than this are dropped
    lethal_probability: 0.5               # cost >= this is 100 (lethal) in the grid, in (0, 1]
    uncertainty_policy: cost              # uncertain cells in the costmap: ignore, cost
                                          # (raised toward lethal), lethal, unknown (-1)
    uncertainty_threshold: 0.5            # uncertainty at which lethal / unknown act, (0, 1]

# Online learning from the drive (docs/online.md): off unless `learn: true` / --learn.
learn: false
learn_from_nothing: false                 # true: a fresh decoder, `model` gives its settings
# learn_out: /opt/vstrong/runs/vstrong-online  # default: MODEL-online beside the model
checkpoint_every_s: 30.0                  # seconds of image stamps; one more at shutdown
online:                                   # OnlineConfig keys (docs/online.md "Knobs")
  lr: 0.001
  steps_per_frame: 2
  mode: thread                            # thread: background worker; sync: in the loop
