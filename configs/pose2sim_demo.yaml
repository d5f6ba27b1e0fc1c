# The Pose2Sim demo capture (../shared/data/pose2sim_demo): 4 portrait cameras, no background
# plate, a second person in the background, a subject balancing on a treadmill.
# torchmocap run configs/pose2sim_demo.yaml --capture ../shared/data/pose2sim_demo --out runs/p2s
device: cpu
batch_size: 8
calibration:
  refine: landmarks  # the QCA calibration is 12 px off in cam01 and cam03 for this footage (docs/pose2sim_demo.md)
silhouettes:
  method: mediapipe
hull:
  voxel_size: 0.015   # 1.5 cm: +0.004..0.009 IoU over 2 cm once the cameras agree (docs/pose2sim_demo.md)
  min_views: 4
  coarse_frames: 20   # the volume from 20 frames: with 5, the reaching arm of frames 85-92 touched its +y face
body:
  num_points: 3000
  hull_volume_factor: 1.45  # a 4-view hull holds phantom volume; best IoU of 1.3/1.45/1.6 with the refined cameras
track:
  first_frame:
    init: landmarks          # MediaPipe's 2D landmarks, triangulated: the start pose and an anchor term
  landmarks:
    weight: 10               # per joint, in units of one point pair
  terms:
    temporal_weight: 10      # orientation prior towards the predicted pose: no twist flips, smooth angles
    elbow_hinge_weight: 0    # the landmarks anchor the wrists here; with the default 20: IoU 0.806/0.807/0.813/0.802
  solve:
    iterations: 25
output:
  overlays: true
  overlay_frames: 3
  overlay_video: true
