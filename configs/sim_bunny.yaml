# The Stanford bunny simulated in the geometry of the paper's bunny_transient.mat (Ahn et al.,
# ICCV 2019): a 0.5 m wall scanned confocally, 4.8 mm (16 ps) bins, the bunny 0.3-0.5 m behind
# the wall, facing it, with self-occlusion and SPAD noise. Speed against MIP depth error.
#   nlosjax run configs/sim_bunny.yaml --out runs
# The mesh is the lowest-resolution Stanford bunny in ../shared/data (Stanford 3D Scanning
# Repository). Relative paths are resolved against THIS FILE's folder (configs/), so the data
# folder beside the checkout is ../../shared/data; set NLOSJAX_DATA to read it elsewhere.
# About 2 minutes on two CPU cores (32 x 32 scan; the paper's file has 64 x 64).
name: sim_bunny
data:
  simulate:
    scene:
      - kind: mesh
        path: ${NLOSJAX_DATA:-../../shared/data}/meshes/bun_zipper_res4.ply
        center: [0.0, 0.0, 0.4]
        size: 0.25               # largest bounding-box extent (m)
        rotation: [0, 180, 0]    # the mesh is authored y-up facing +z: turn it to the wall
    scan_points: 32
    wall_width: 0.5
    bin_width: 0.0048            # m of path (16 ps), as in bunny_transient.mat
    n_samples: 60000
    visibility: true
    noise: {photons: 2.0e6, dark: 0.02, ambient: 0.02, jitter_sigma: 0.006}
    seed: 0
grid:
  lo: [-0.25, -0.25, 0.27]       # the paper's grid for its bunny
  hi: [0.25, 0.25, 0.53]
  shape: [48, 48, 24]
methods:
  - bp
  - {method: fbp, options: {filter: laplacian}}
  - {method: gram-wiener, sweep: {snr: {start: 10, stop: 10000, num: 4, scale: log}}}
  - {method: gram-cg, sweep: {max_steps: [5, 20, 50]}}
  - {method: lct, sweep: {snr: [0.01, 0.1, 1.0]}}   # O'Toole et al. 2018
  - fk                                                 # Lindell et al. 2019
  - {method: gram-fista, options: {nonneg: true}, sweep: {l1: [0.0, 0.01]}}
  - {method: full-cg, options: {max_steps: 20}}
