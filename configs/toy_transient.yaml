# The paper's real SPAD capture of its toy scene (conv_nlos data/toy_transient.mat, Ahn et al.,
# ICCV 2019): confocal 26 x 26, 223 bins of 19.2 mm (64 ps), uint8 photon counts. The file
# carries the paper's reconstruction grid. No ground truth: the error is measured against the
# least-squares solution on the full operator (full-cg, paper P1, stopped early at 30 steps,
# which regularises the noisy real data).
#   nlosjax run configs/toy_transient.yaml --out runs
# Relative paths are resolved against THIS FILE's folder (configs/): the data folder beside
# the checkout is ../../shared/data; set NLOSJAX_DATA to read it elsewhere.
# About 1-2 minutes on two CPU cores.
name: toy_transient
data:
  capture:
    path: ${NLOSJAX_DATA:-../../shared/data}/conv_nlos/toy_transient.mat
grid:
  kind: file                   # the paper's grid stored in the file ...
  shape: [40, 40, 40]          # ... at this resolution (null: the paper's 105 x 105 x 105)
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
