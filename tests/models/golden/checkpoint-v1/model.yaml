method: vstrong
format: '1'
model:
  encoder: efficientnet-lite1
  encoder_weights: null
  decoder:
    dim: 64
    hidden: 128
    groups: 8
    head_layers: 2
    head: conv
    scales: 0
  ema_alpha: 0.999
  input_width: 96
  input_height: 64
calibration:
  source: isotonic
  scores:
  - -0.5
  - 0.0
  - 0.5
  costs:
  - 0.9
  - 0.5
  - 0.1
  slope: 0.001
  info: {}
