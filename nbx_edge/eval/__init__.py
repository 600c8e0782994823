"""`nbx-edge eval`: the paper's pose-noise robustness experiment against TSDF, plus planner safety.

Offline only: needs the `eval` extra (open3d, scipy, matplotlib), imported lazily inside this
package and never by the runtime. Modules, one concept each:

- `sequences`: evaluation inputs (Redwood folder, simulated flight) in a gravity-aligned world frame.
- `noise`: the paper's pose noise (horizontal translation, optional yaw), seeded.
- `tsdf`: the TSDF baseline (Open3D VoxelBlockGrid, with free-space carving).
- `voxel_queries`: dense tri-state voxel grid and its segment queries (for the TSDF baseline).
- `ground_truth`: reference surfaces and exact segment collisions (sim SDF / Redwood reference mesh).
- `metrics`: accuracy, completeness, recall (with and without floor) from dense surface samples.
- `safety`: random planner segments near surfaces; false-free / false-blocked rates.
- `methods`: the mapping methods under test behind one small interface.
- `harness`: the driver loop; `report`: results.json, table.md, plots.
"""
