# Configuration of `torchmocap demo` (shipped inside the package).
device: cpu
batch_size: 8
silhouettes:
  method: plate
hull:
  voxel_size: 0.01
body:
  num_points: 5000
track:
  solve:
    iterations: 25
    backend: kdtree
output:
  overlays: true
  overlay_frames: 2
