format: vstrong-log
format_version: 1
name: golden
camera:
  width: 8
  height: 6
  fx: 5.0
  fy: 5.0
  cx: 3.5
  cy: 2.5
  distortion: []
T_vehicle_camera:
- [0.0, 0.0, 1.0, 0.5]
- [-1.0, 0.0, 0.0, 0.0]
- [0.0, -1.0, 0.0, 1.2]
- [0.0, 0.0, 0.0, 1.0]
vehicle: {track_width: 1.6, wheelbase: 2.5, length: 3.5, width: 1.9, rear_overhang: 0.5}
depth: {encoding: png16, scale: 0.001}
ontology: []
frames: frames.csv
poses: poses.csv
ego_mask: ego_mask.png
