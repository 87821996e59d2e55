# OPPOConfig for halfcheetah-medium (paper appendix values; see README "Defaults").
# oppo-sb train --dataset minari:halfcheetah-medium --config benchmarks/configs/halfcheetah-medium.yaml
context_len: 20
batch_size: 64
pref_batch_size: 64
n_layer: 3
embed_dim: 128
encoder_heads: 2
policy_heads: 1
dropout: 0.1
z_dim: 8  # the appendix gives 8 for HalfCheetah (rows before 2026-12-16 ran 16)
alpha: 0.5
beta: 0.1
margin: 1.0
learning_rate: 1.0e-4
warmup_steps: 10000
z_star_lr: 1.0e-3
