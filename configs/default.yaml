# The built-in defaults, written out. Every key is documented in torchmocap/config.py.
# Override any of them on the command line: torchmocap run configs/default.yaml --capture C --out R icp.w_joint=5
device: cpu
dtype: float32
batch_size: 8
silhouettes:
  method: auto          # masks if silhouettes/ exists, else plates if background/ exists, else temporal median
hull:
  voxel_size: 0.02
  bounds: null          # null: found by a coarse first pass over the cameras' region
  min_views: 2
  coarse_to_fine: true
body:
  model: null           # null: select by stature and volume
  num_points: 3000
icp:
  iterations: 15
  w_point: 1.0
  w_joint: 10.0
  backend: kdtree
  symmetric: true
