# HiVT-64 on the shared Argoverse 1 sample: all 2,727 train sequences (train and train_extra), all 200 val
# sequences, centerline maps; sized for the project's 2-core CPU machine (run it with OMP_NUM_THREADS=1
# NUMBA_NUM_THREADS=1 on a busy machine, where two torch or numba threads spin-wait for each other and run
# 3-10x slower). Every training stops by the convergence rule (docs/protocol.md, "When a stage stops") on
# the dev split: 10 % of the train sequences, held out; the tables read the val split only.
# HiVT needs optimiser steps more than epochs here (docs/results/hivt_av1_cpu.md: 400 steps leave it worse
# than constant velocity, 1,750 beat it): batches of 8 at lr 2e-3, up to 30 epochs of ~307 steps, the rate
# halved after every 2 epochs without a 0.5 % dev improvement, stopped after 4. Against the full-scale
# config (hivt_av1.yaml): a 30 m local radius instead of 50, no IT models (Table 1 has no IT row; the labels
# come from the IR model cut to each horizon: labels.source ir), FSN fine-tuned up to 3 epochs at lr 5e-4.
# Seeds: IR, the labels and the pre-trained APM train once (seed 0). IR+ft (the control: IR fine-tuned up
# to 3 epochs at lr 5e-4 in FSN's data order with HiVT's own loss) and FSN (Fréchet score, KL) repeat under
# seeds 0 and 1, so Table 1's FSN row carries a paired interval over agents and seeds; the KL-off row
# trains under seed 0 only (ablation.seeds). The score ablation (FDE, ADE) is left to the demo here; add it
# with -o "ablation.scores=[frechet,fde,ade]"; IT models with -o "horizons.it=[10,20,30]" -o labels.source=it.
name: hivt_av1_cpu
seed: 0
seeds: [0, 1]
device: cpu
adapter: hivt
model: {embed_dim: 64, local_radius: 30.0}
data:
  format: argoverse1
  train:
    - ${FSN_SHARED_DATA:-../shared/data}/argoverse1/forecasting/train/data
    - ${FSN_SHARED_DATA:-../shared/data}/argoverse1/forecasting/train_extra/data
  val: ${FSN_SHARED_DATA:-../shared/data}/argoverse1/forecasting/val/data
  map_dir: ${FSN_SHARED_DATA:-../shared/data}/argoverse1/map_centerlines
  radius_m: 30.0
horizons:
  future: 30
  table: [5, 10, 15, 20, 25, 30]
  it: [30]
  labels: [5, 10, 15, 20, 25, 30]
  bank: [5, 10, 15, 20, 25, 30]
train: {epochs: 30, batch_size: 8, lr: 2.0e-3, weight_decay: 1.0e-4}
converge: {dev_fraction: 0.1, patience: 4, min_delta: 0.005, lr_patience: 2, lr_factor: 0.5, warmup_epochs: 1}
labels: {source: ir, score: frechet, reduction: min}
apm: {epochs: 30, lr: 1.0e-3}
fsn: {epochs: 3, lambda_kl: 0.5, route: all, lr: 5.0e-4}
ablation: {scores: [frechet], kl: [true, false], seeds: [0]}
eval: {batch_size: 32}
