# QCNet on generated Argoverse 2 scenarios, sized for the project's 2-core CPU machine:
# `fsn generate runs/av2-data --format argoverse2 --train 800 --val 100 --seed 0` (3.5 min, 276 MB; FSN_AV2_DATA
# moves them), then `OMP_NUM_THREADS=1 fsn run adapters/fsn_qcnet/configs/qcnet_av2_cpu.yaml` (hours: about
# 0.36 s of training per scene and epoch, FSN's steps 2.9x that); the 4 real scenarios of the shared sample are
# scored afterwards with fsn eval RUN --data ../shared/data/argoverse2/val --format argoverse2 (too few to train
# on). Every training stops by the convergence rule (docs/protocol.md, "When a stage stops") on the dev split
# (10 % of the train scenarios, held out); the tables read the val split. Against the authors' settings
# (qcnet_av2.yaml): hidden 32 with 2 heads of 16, 16 frequency bands, 1 agent and 1 decoder layer, radii of
# 30 m (agents) and 50 m (map), a time span of 5 steps and the last 10 historical steps for the decoder;
# batches of 4 at lr 1e-3 for up to 30 epochs; no IT models (the labels come from the IR model cut to each
# horizon). The bank holds whole per-horizon decoders at 10, 20, ..., 60 steps, Table 1 at those horizons.
# Seeds: IR, the labels and the APM once (seed 0); IR+ft (the equal-compute control) and FSN under seeds 0
# and 1; the KL-off row under seed 0.
name: qcnet_av2_cpu
seed: 0
seeds: [0, 1]
device: cpu
adapter: qcnet
model: {hidden_dim: 32, num_heads: 2, head_dim: 16, num_freq_bands: 16, num_agent_layers: 1, num_dec_layers: 1,
        pl2pl_radius: 50.0, pl2a_radius: 30.0, a2a_radius: 30.0, pl2m_radius: 50.0, a2m_radius: 50.0, time_span: 5,
        num_t2m_steps: 10}
data:
  format: argoverse2
  train: ${FSN_AV2_DATA:-runs/av2-data}/train
  val: ${FSN_AV2_DATA:-runs/av2-data}/val
  radius_m: 50.0
horizons:
  future: 60
  table: [10, 20, 30, 40, 50, 60]
  it: [60]
  labels: [10, 20, 30, 40, 50, 60]
  bank: [10, 20, 30, 40, 50, 60]
train: {epochs: 30, batch_size: 4, lr: 1.0e-3, weight_decay: 1.0e-4, grad_clip: 5.0}
converge: {dev_fraction: 0.1, patience: 4, min_delta: 0.005, lr_patience: 2, lr_factor: 0.5, warmup_epochs: 1}
labels: {source: ir, score: frechet, reduction: min}
apm: {epochs: 30, lr: 1.0e-3}
fsn: {epochs: 2, lambda_kl: 0.5, route: all, lr: 5.0e-4}
ablation: {scores: [frechet], kl: [true, false], seeds: [0]}
eval: {batch_size: 8}
