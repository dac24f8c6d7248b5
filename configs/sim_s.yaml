# The paper's simulated S (Ahn et al., ICCV 2019, Fig. 5): a 0.3 m letter S facing a 0.6 m wall
# at 0.4 m, scanned confocally with SPAD noise. Speed against MIP depth error for the
# baselines (bp, fbp, LCT, f-k), the Gram approximations (P2: gram-wiener, gram-cg), the
# regularised Gram solvers (P3: gram-fista, gram-admm) and the exact least squares on A
# (P1: full-cg).
#   nlosjax run configs/sim_s.yaml --out runs
# About 2-3 minutes on two CPU cores. Every key not given keeps its default
# (`nlosjax config new` lists them all).
name: sim_s
data:
  simulate:
    scene:
      - {kind: letter_s, center: [0.0, 0.0, 0.4], size: 0.3}
    scan_points: 32
    wall_width: 0.6
    bin_width: 0.01          # m of path (33 ps)
    n_samples: 60000
    noise: {photons: 2.0e6, dark: 0.02, ambient: 0.02, jitter_sigma: 0.006}
    seed: 0
grid:
  lo: [-0.3, -0.3, 0.2]
  hi: [0.3, 0.3, 0.6]
  shape: [32, 32, 32]
methods:
  - bp
  - {method: fbp, options: {filter: laplacian}}
  - {method: gram-wiener, sweep: {snr: {start: 10, stop: 10000, num: 4, scale: log}}}
  - {method: gram-cg, sweep: {max_steps: [5, 20, 50]}}
  - {method: lct, sweep: {snr: [0.01, 0.1, 1.0]}}   # O'Toole et al. 2018
  - fk                                                 # Lindell et al. 2019
  - {method: gram-fista, options: {nonneg: true}, sweep: {l1: [0.0, 0.01, 0.05]}}
  - {method: gram-admm, options: {nonneg: true, max_steps: 50}, sweep: {tv: [0.001, 0.01]}}
  - {method: full-cg, options: {max_steps: 20}}
