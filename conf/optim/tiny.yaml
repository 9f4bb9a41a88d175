# @package _global_
# The tiny preset trains from scratch on a CPU. Many small steps learn faster per CPU-second than few large ones
# (measured on the PP data, same 6400 samples: batch 16 x 400 steps I_a PR 54%, batch 4 x 1600 68%, batch 2 x 3200
# 71%), so SFT runs the paper's batch of 2 with a larger learning rate and a fixed step budget that fits the main
# job in about 10 minutes on 2 cores (twice the steps, 8000, overfits the 1053 training frames: I_a 60%).
# All of these are single runs of the default init; the init seed alone spreads I_a PR by +-12 points (62.5 +- 12.3 over
# model.tiny_seed=0,1,2), and so does a ~1e-8 change in float rounding (61% I_a with the same seed), so weigh new
# comparisons over seeds (sweeps/experiment/tiny_capacity.yaml).
# Learning rate (session 6, same data and steps, I_a PR / I_b PR / IoU): 5e-4 gives 76.3 / 72.8 / 0.213 with the
# default init and 73.1 / 68.5 / 0.181 with model.tiny_seed=1, against 67.0 / 60.9 / 0.138 and 48.4 / 29.4 / 0.090
# (session 3) at 1e-3; 2.5e-4 gives 61.3 / 50.9 / 0.086 and 3e-3 was worse (session 2). The probes below ran at 1e-3.
# Other sizes do worse with this recipe (single runs, session 6, I_a PR / I_b PR / IoU): decoder 256 wide 60.2 / 50.5
# / 0.018, ViT 128 wide 48.0 / 30.5 / 0.055, 112 px frames 52.7 / 48.8 / 0.094, against 67.0 / 60.9 / 0.138. With the
# GT box drawn on the frames the 1e-3 recipe reached 89.3 / 87.8 / 0.516: the box read-out is learned, finding the polyp
# is not.
# At 5e-4 (session 7, default init): 5000 steps 55.6 / 38.7 / 0.074 (the longer cosine is worse, not better); 3 decoder
# layers (model.tiny_layers=3, 8.6 vs 11.9 it/s, ~10 min from empty caches) 76.0 / 71.7 / 0.232, i.e. no gain;
# data.augment=flips 71.3 / 68.1 / 0.241, and with model.tiny_seed=1 65.6 / 57.4 / 0.104 (without: 73.1 / 68.5 / 0.181).
# Session 8: where the box error comes from. The model above fits its own training frames no better than the held-out
# ones (IoU 0.26 vs 0.21): it underfits. Its vision tower is not the limit by capacity: the same 2-layer 64-wide
# tower with a soft-argmax box head and an MSE loss (endovla_jax/train/grounding.py) localises the polyp to 6.5 px
# (head IoU 0.53-0.57 held out) in 1000 steps of 8 frames, where SFT alone leaves the whole model at 24 px. Hence the
# vision warm-up below (the stand-in for the pretrained tower the paper starts from), with the tower then frozen in
# SFT (faster steps: 13.7 vs 9.1 it/s at 3 layers). Single runs, I_a PR / I_b PR / IoU: 2 decoder layers + warm-up
# 86.0 / 76.7 / 0.227; 3 layers + warm-up 79.2 / 72.8 / 0.355 (tower trained on in SFT: 0.327; a 2000-step warm-up
# 0.381). Tried without the warm-up and dropped: merge size 1 (256 visual tokens of 14 px) 75.6 / 70.6 / 0.182, a
# 4-layer tower 71.7 / 72.4 / 0.164. With the tower solved, the decoder's read-out of positions as digits is the gap
# to IoU 0.5 (per-token cross-entropy of the boxes' second digits is still ~2 nats, near uniform). The default as
# committed (3 layers, 800 warm-up steps, lr 5e-4) from empty caches: 81.4 / 77.8 / 0.388 in 8 min 55 s; at lr 1e-3
# (1000 warm-up steps) 84.6 / 79.9 / 0.295; with 4 decoder layers 83.2 / 77.4 / 0.397 (9.5 min with the dataset
# cached: within the spread of 3 layers and over the time budget).
# Session 9: with the tower frozen, IoU grows with the number of I_b samples SFT sees (warm-up fixed, I_a PR / I_b PR /
# IoU): 4000 steps of the plain mix 81.4 / 77.8 / 0.388 (4000 I_b samples), 6000 steps 84.2 / 82.1 / 0.455, 8000
# steps 86.0 / 84.2 / 0.514 (16.5 min); I_b alone for 4000 steps (8000 I_b samples) - / 83.5 / 0.485; batch 1 x 8000
# 83.2 / 81.0 / 0.413. Hence: each I_b example three times per epoch (data.prompt_repeats), and the frozen tower's
# features computed once (data.cache_tower_features: 74.6 -> 60.8 ms per step), which pays for 5000 steps. I_b x 3,
# 5000 steps: 82.4 / 89.3 / 0.495 (median centre error 7 px, was 13); with the auxiliary box regression from the
# decoder's answer states (box_readout, endovla_jax/train/grounding.py) 85.7 / 86.0 / 0.526 (at 4000 steps of the
# plain mix it changed nothing: 0.389). As committed, from empty caches: 9 min 38 s, 85.7 / 86.0 / 0.526; with
# model.tiny_seed=1 81.0 / 84.2 / 0.498 (8 min 1 s, dataset cached). I_b x 4: 86.4 / 83.9 / 0.512 and, seed 1,
# 81.0 / 79.9 / 0.462 (no better than x 3). Tried and dropped: digit embeddings initialised on a half circle (ordinal
# logits: 0.362 at 4000 steps), XLA CPU flags (ynn fusions off, xnnpack off, oneDNN: <= 9% per step), 2 host devices
# data-parallel (54.5 vs 55.5 ms per step).
# Its processor feeds the model 224x224 frames (max_pixels), so its simulator data is rendered at 224x224 (3x less
# generation time than the paper's 400x400; labels, FR and boxes scale).
vision_warmup: {steps: 800, lr: 1.0e-3, batch_size: 8, freeze: true}
box_readout: {weight: 10.0}
checkpoint_every: 500                   # ~0.35 s a save: 25 saves were 3% of the SFT phase
sft: {lr: 5.0e-4, schedule: cosine, warmup_steps: 100, batch_size: 2, epochs: 1.0, max_steps: 5000, weight_decay: 0.01, trainable: full}
rft: {lr: 2.0e-4, schedule: constant, batch_size: 8, epochs: 1.0, max_steps: 60}
data: {frame_size: 224, cache_tower_features: true, prompt_repeats: {ib: 3}}
