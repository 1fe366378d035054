# HiVT-64 on a subset of the shared Argoverse 1 sample (400 of its 1,000 train sequences, all 200 val
# sequences, centerline maps), sized to finish within 90 minutes on the project's 2-core CPU machine while
# other jobs share it (load 5-9 on 2 cores on 2026-12-14): run it with OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1
# on a busy machine, where two torch or numba threads spin-wait for each other and run 3-10x slower (the
# labels stage took 19 minutes with numba's two threads; an FSN epoch 47 s with one, several minutes with
# two). Against the full-scale config (hivt_av1.yaml):
# a 30 m local radius instead of 50, batches of 8 at lr 2e-3 for 8 epochs (more optimiser steps on a small
# set), no IT models (Table 1 has no IT row; the labels come from the IR model cut to each horizon:
# labels.source ir), FSN fine-tuned 2 epochs from the IR model at lr 5e-4.
# Seeds: IR, the labels and the pre-trained APM train once (seed 0). IR+ft (the control: IR fine-tuned
# 2 epochs at lr 5e-4 in FSN's data order with HiVT's own loss) and FSN (Fréchet score, KL) repeat under
# seeds 0, 1 and 2, so Table 1's FSN row carries a paired interval over agents and seeds; the KL-off row
# trains under seed 0 only (ablation.seeds). The score ablation (FDE, ADE) is left to the demo here; add it
# with -o "ablation.scores=[frechet,fde,ade]". On an idle machine, -o data.max_train=null -o train.epochs=10
# -o "horizons.it=[10,20,30]" -o labels.source=it -o fsn.epochs=4 gives the previous sizing with IT models
# (about 60 minutes with 3 seeds).
name: hivt_av1_cpu
seed: 0
seeds: [0, 1, 2]
device: cpu
adapter: hivt
model: {embed_dim: 64, local_radius: 30.0}
data:
  format: argoverse1
  train: ${FSN_SHARED_DATA:-../shared/data}/argoverse1/forecasting/train/data
  val: ${FSN_SHARED_DATA:-../shared/data}/argoverse1/forecasting/val/data
  map_dir: ${FSN_SHARED_DATA:-../shared/data}/argoverse1/map_centerlines
  radius_m: 30.0
  max_train: 400
horizons:
  future: 30
  table: [5, 10, 15, 20, 25, 30]
  it: [30]
  labels: [5, 10, 15, 20, 25, 30]
  bank: [5, 10, 15, 20, 25, 30]
train: {epochs: 8, batch_size: 8, lr: 2.0e-3, weight_decay: 1.0e-4}
labels: {source: ir, score: frechet, reduction: min}
apm: {epochs: 30, lr: 1.0e-3}
fsn: {epochs: 2, lambda_kl: 0.5, route: all, lr: 5.0e-4}
ablation: {scores: [frechet], kl: [true, false], seeds: [0]}
eval: {batch_size: 32}
