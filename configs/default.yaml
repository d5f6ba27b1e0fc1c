# The built-in defaults, written out (python -c "from torchmocap.config import RunConfig, to_yaml; print(to_yaml(RunConfig()))").
# Every key is documented in torchmocap/config.py; tests/test_config.py checks that this file equals the defaults.
# Override any of them on the command line: torchmocap run configs/default.yaml --capture C --out R track.terms.w_joint=50
device: cpu
dtype: float32
batch_size: 8
threads: 1
start: 0
stop: null
seed: 0
capture:
  cameras: null
  camera_names: {}
  aspect: letterbox
calibration:
  refine: none
  refine_frames: 20
  refine_prior: 3.0
  refine_warn_deg: 1.0
silhouettes:
  method: auto
  params: {}
  median_frames: 25
  mediapipe_threshold: 0.5
  mediapipe_complexity: 1
  colour_model: false
  colour_model_floor_radius: 3.0
hull:
  voxel_size: 0.01
  bounds: null
  max_extent:
  - 3.0
  - 3.0
  - 3.0
  min_views: 2
  max_background_views: auto
  fault_fraction: 0.06
  fault_ratio: 2.0
  coarse_to_fine: true
  max_surface_points: 15000
  surface_offset: 0.0
  coarse_voxel_size: 0.05
  coarse_min_views: null
  coarse_frames: 5
  coarse_every: 30
  margin: 0.25
  contour_rays: 400
body:
  model: null
  select_frames: 5
  sex: null
  num_points: 5000
  scale_to_stature: true
  max_scale: 0.08
  min_skin_weight: 0.0
  fit: shape
  shape:
    components: 40
    w_ray: 1.0
    w_hull: 0.2
    w_hull_back: 0.0
    w_joint: 1.0
    w_prior: 0.005
    scale_sd: 0.02
    max_distance: 0.05
    ray_max_cos: 0.3
    ray_window: 0.01
    vertices: 3000
    hull_points: 3000
    stature_sd: 0.005
    mass_sd: 0.03
    shift_sd: 0.02
    frames: 6
    rounds: 3
    steps: 2
    pose_joint_scale: 1.0
    chain: repass
  subject: null
  stature: null
  mass: null
  hull_volume_factor: 1.15
track:
  solve:
    iterations: 25
    damping: 0.001
    max_trials: 8
    xtol: 1.0e-06
    ftol: 1.0e-10
    backend: kdtree
    nn_voxel_size: 0.01
    cache_nn: true
    max_distance: 0.1
    max_normal_angle_deg: 45.0
    symmetric: false
  terms:
    w_point: 1.0
    w_joint: 100.0
    joint_weights: {}
    hard_joints: false
    hard_joint_weight: 1000000.0
    skinning: true
    silhouette_weight: 2.0
    ray_min_cos: 0.5
    temporal_weight: 0.0
    knee_hinge_weight: 20.0
    elbow_hinge_weight: 20.0
    wrist_weight: 0.0
    limit_weight: 0.0
    knee_min_flexion_deg: -5.0
    elbow_min_flexion_deg: -5.0
  first_frame:
    init: auto
    heading_hypotheses: 8
    min_travel: 0.1
    window: 8
    decisive_margin: 0.1
    min_margin: 0.03
    score_distance: 0.05
    screen_points: 2000
    iterations: 40
    coarse_iterations: 20
    coarse_joint_weight: 10000.0
    symmetric: false
  frames:
    constant_velocity: true
    coarse_iterations: 10
    coarse_distance: 0.2
    coarse_points: 0
    min_points: 50
  landmarks:
    weight: 20.0
    restart: false
    smooth: 9
    max_error_px: 25.0
  refine:
    passes: 1
    joint_scale: 0.05
    joint_prior: 0.3
    warm_start: false
quality:
  iou_drop: 0.25
  min_iou: 0.5
  angle_margin_deg: 0.0
  max_joint_speed: 15.0
  min_matched_fraction: 0.5
output:
  overlays: true
  overlay_frames: 3
  overlay_video: false
  overlay_video_max_side: 540
  plots: true
