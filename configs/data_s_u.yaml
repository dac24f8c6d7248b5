# The real SPAD capture of the letters "SU" from the LCT paper (O'Toole et al., Nature 2018;
# Stanford LCT data_s_u.mat): confocal 64 x 64 on a 0.7 m wall, 4 ps bins. Preprocessed as the
# reference LCT code does (nlosjax.io.stanford.LCT_REFERENCE: 4x binning to 16 ps, the first
# 600 native bins, the direct wall return, zeroed). The file suggests no grid: kind auto spans
# what the time window reaches. No ground truth: the error is measured against the
# least-squares solution on the full operator (full-cg, paper P1, stopped early at 30 steps).
#   nlosjax run configs/data_s_u.yaml --out runs
# Relative paths are resolved against THIS FILE's folder (configs/): the data folder beside
# the checkout is ../../shared/data; set NLOSJAX_DATA to read it elsewhere.
# About 1-2 minutes on two CPU cores (scan pooled 2 x 2 to 32 x 32, a 32 x 32 x 64 grid).
name: data_s_u
data:
  capture:
    path: ${NLOSJAX_DATA:-../../shared/data}/stanford_lct/data_s_u.mat
    options: {bin_factor: 4, zero_bins: 600}   # LCT_REFERENCE
    downsample: 2
grid:
  kind: auto                   # the depths the time window reaches (~0-1.2 m) ...
  shape: [32, 32, 64]          # ... at this resolution
methods:
  - bp
  - {method: fbp, options: {filter: laplacian}}
  - {method: gram-wiener, sweep: {snr: {start: 10, stop: 10000, num: 4, scale: log}}}
  - {method: gram-cg, sweep: {max_steps: [5, 20]}}
  - {method: lct, sweep: {snr: [0.01, 0.1, 1.0]}}   # O'Toole et al. 2018
  - fk                                                 # Lindell et al. 2019
  - {method: gram-fista, options: {nonneg: true}, sweep: {l1: [0.0, 0.01]}}
metrics:
  reference: {method: full-cg, options: {max_steps: 30}}
