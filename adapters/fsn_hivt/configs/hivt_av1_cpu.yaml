# HiVT-64 on the shared Argoverse 1 sample (1,000 train / 200 val sequences, centerline maps), sized to
# finish within 60 minutes on a 2-core CPU. Against the full-scale config (hivt_av1.yaml): a 30 m local
# radius instead of 50 (a third fewer agent-agent and lane-agent edges per step), batches of 8 at lr 2e-3
# for 10 epochs (more optimiser steps on a small set), IT trained at 10 and 20 steps only (IT at 5 is IT-10
# cut to 5, IT at 15 is IT-20 cut, IT at 25 and 30 is the IR model; results.json records which model
# serves each column), FSN fine-tuned 4 epochs from the IR model at lr 5e-4.
# Seeds: IR, IT, the labels and the pre-trained APM train once (seed 0; together ~26 of the run's minutes).
# IR+ft (the control: IR fine-tuned 4 epochs at lr 5e-4 in FSN's data order, HiVT's own loss), FSN with
# KL and its KL-off twin repeat under seeds 0, 1 and 2 (3 x 3 x ~3.5 min), so each FSN row carries a
# paired interval over agents and seeds. The score ablation (FDE, ADE scores) is left to the demo here: at
# one seed its rows cannot be told apart (the previous run put them within 0.1 m); add them back with
# -o "ablation.scores=[frechet,fde,ade]" (about 8 more minutes at ablation.seeds [0]).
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
horizons:
  future: 30
  table: [5, 10, 15, 20, 25, 30]
  it: [10, 20, 30]
  labels: [5, 10, 15, 20, 25, 30]
  bank: [5, 10, 15, 20, 25, 30]
train: {epochs: 10, batch_size: 8, lr: 2.0e-3, weight_decay: 1.0e-4}
labels: {source: it, score: frechet, reduction: min}
apm: {epochs: 30, lr: 1.0e-3}
fsn: {epochs: 4, lambda_kl: 0.5, route: all, lr: 5.0e-4}
ablation: {scores: [frechet], kl: [true, false]}
eval: {batch_size: 32}
