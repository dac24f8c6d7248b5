# The paper's own simulated bunny (conv_nlos data/bunny_transient.mat, Ahn et al., ICCV 2019):
# confocal 64 x 64 on a 0.5 m wall, 300 bins of 4.8 mm (16 ps). The file carries the paper's
# reconstruction grid (grid kind default/file uses its bounds). There is no ground-truth
# volume, so the error is measured against a reference: the exact least-squares solution on
# the full operator (full-cg, paper P1), i.e. how closely each fast method reproduces it.
#   nlosjax run configs/bunny_transient.yaml --out runs
# Relative paths are resolved against THIS FILE's folder (configs/): the data folder beside
# the checkout is ../../shared/data; set NLOSJAX_DATA to read it elsewhere.
# About 3 minutes on two CPU cores (scan pooled 2 x 2 to 32 x 32, a 48 x 48 x 24 grid).
name: bunny_transient
data:
  capture:
    path: ${NLOSJAX_DATA:-../../shared/data}/conv_nlos/bunny_transient.mat
    downsample: 2              # 64 x 64 -> 32 x 32 scan points (1 for the full file)
grid:
  kind: file                   # the paper's grid stored in the file ...
  shape: [48, 48, 24]          # ... at this resolution (null: the paper's 105 x 105 x 53)
methods:
  - bp
  - {method: fbp, options: {filter: laplacian}}
  - {method: gram-wiener, sweep: {snr: {start: 10, stop: 10000, num: 4, scale: log}}}
  - {method: gram-cg, sweep: {max_steps: [5, 20, 50]}}
  - {method: lct, sweep: {snr: [0.01, 0.1, 1.0]}}   # O'Toole et al. 2018
  - fk                                                 # Lindell et al. 2019
  - {method: gram-fista, options: {nonneg: true}, sweep: {l1: [0.0, 0.01]}}
  - {method: full-cg, options: {max_steps: 10}}
metrics:
  reference: {method: full-cg, options: {max_steps: 50}}
