"""Scale-out on a device mesh (endovla_jax.sharding) checked on 8 fake CPU devices, and on 2 processes x 4.

XLA_FLAGS=--xla_force_host_platform_device_count=N only takes effect before JAX starts its backend, and the
rest of the suite shares this pytest process, so the multi-device checks run in subprocesses: this file executed
as a script. `python tests/test_sharding.py DIR` (8 devices) runs every single-process check, paying the compile
cost once, and writes DIR/results.json plus the reference adapters; `... DIR --multihost` is one of two processes
(4 devices each, gloo collectives, started from JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID as
on a cluster) that train on one global mesh and checkpoint. The tests assert on their JSON against independent
references: the single-device computation, the sharding rules as written in the module docstring, the values
that were saved. Spec arithmetic (divisibility fallback, rule lookup) runs in-process on an AbstractMesh.
"""

import json
import os
import subprocess
import sys

if __name__ == "__main__":  # a worker: fake CPU devices, set before jax is imported (+ conftest's MJX flags)
  os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={4 if '--multihost' in sys.argv else 8}"
  os.environ["JAX_PLATFORMS"] = "cpu"
  from endovla_jax.xla_flags import set_mjx_cpu_flags
  set_mjx_cpu_flags()

import numpy as np  # noqa: E402
import pytest  # noqa: E402

VOCAB, IMG, VS, VE, EOS, PAD = 64, 60, 61, 62, 63, 59
GRID = np.array([1, 4, 4])  # 16 patches -> 4 merged image tokens
ROWS = 8                    # divides the batch axes (data x fsdp) of every mesh below
TOL = 1e-5


# ------------------------------------------------------------------------------------------------ the worker

def _model_and_batch():
  import jax
  from flax import nnx

  from endovla_jax.model import config as C
  from endovla_jax.model import lora as L
  from endovla_jax.model.batch import model_batch
  from endovla_jax.model.qwen2vl import Qwen2VL

  cfg = C.tiny(VOCAB, image_token_id=IMG, video_token_id=58, vision_start_token_id=VS, vision_end_token_id=VE,
               eos_token_ids=(EOS, PAD), pad_token_id=PAD, num_layers=1)
  model = Qwen2VL(cfg, rngs=nnx.Rngs(0))
  L.apply_lora(model, L.LoRAConfig(rank=4, alpha=8), nnx.Rngs(1))
  for path, v in nnx.iter_graph(model):  # non-zero B: adapters change the output
    if isinstance(v, nnx.LoRAParam) and path[-1] == "lora_b":
      v[...] = 0.05 * jax.random.normal(jax.random.key(len(path)), v[...].shape)
  rng = np.random.default_rng(0)
  text, answer = 10, 4
  ids, mask, loss = [], [], []
  for i in range(ROWS):
    pad = i % 3
    toks = [5, VS] + [IMG] * 4 + [VE] + list(rng.integers(0, 50, text + answer))
    ids.append([PAD] * pad + toks + [PAD] * (2 - pad))
    mask.append([0] * pad + [1] * len(toks) + [0] * (2 - pad))
    loss.append([0] * (pad + len(toks) - answer) + [1] * answer + [0] * (2 - pad))
  collated = {"input_ids": np.asarray(ids, np.int32), "attention_mask": np.asarray(mask, np.int32),
              "loss_mask": np.asarray(loss, np.int32), "image_grid_thw": np.tile(GRID, (ROWS, 1)).astype(np.int32),
              "pixel_values": rng.standard_normal((ROWS * 16, 1176)).astype(np.float32)}
  batch = {k: v for k, v in model_batch(collated, cfg).items() if k != "rope_deltas_b"}
  t = batch["input_ids_bt"].shape[1]
  completion = np.zeros((ROWS, t - 1), np.int32)
  completion[:, -6:] = 1
  grpo_batch = dict(batch, completion_mask_bt=completion,
                    advantages_b=rng.standard_normal(ROWS).astype(np.float32))
  return model, batch, grpo_batch


def _spec(x) -> list:
  """The array's PartitionSpec as JSON, one entry per dimension (jax drops trailing Nones)."""
  spec = list(x.sharding.spec) + [None] * (x.ndim - len(x.sharding.spec))
  return [list(p) if isinstance(p, tuple) else p for p in spec]


def _steps(graphdef, tx, loss_fn, state, batch, plan, n=2):
  """n update steps from `state` (trainable, rng, frozen); returns losses, final trainable and opt state."""
  import jax

  from endovla_jax.train import steps as S
  trainable, rng, frozen = state
  opt = tx.init(trainable)
  if plan is not None:
    trainable, rng, frozen = plan.put_state((trainable, rng, frozen))
    opt, batch = plan.put_state(opt), plan.put_batch(batch)
  else:
    trainable, rng, frozen, opt, batch = jax.device_put((trainable, rng, frozen, opt, batch))
  step = S.make_update_step(graphdef, tx, loss_fn, plan)
  losses = []
  for _ in range(n):
    trainable, opt, rng, m = step(trainable, opt, rng, frozen, batch)
    losses.append(float(m["loss"]))
  return losses, trainable, opt


def _max_diff(a, b) -> float:
  import jax
  return max(float(np.max(np.abs(np.asarray(x) - np.asarray(y)))) for x, y in
             zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def _flat(tree) -> dict[str, np.ndarray]:
  import jax

  from endovla_jax.sharding import path_str, to_host
  return {path_str(p): np.asarray(x) for p, x in jax.tree_util.tree_flatten_with_path(to_host(tree))[0]}


def _compilation_cache() -> None:
  """As conftest does for the suite: reuse compiled executables across runs on this machine."""
  import jax
  jax.config.update("jax_compilation_cache_dir", os.path.join(os.path.expanduser("~"), ".cache", "endovla_jax_xla"))
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def worker(out_dir: str) -> None:
  import jax
  import jax.numpy as jnp
  _compilation_cache()
  from flax import nnx

  from endovla_jax import sharding as SH
  from endovla_jax.model import lora as L
  from endovla_jax.model.sampling import Constraint, Sampler, SamplingConfig
  from endovla_jax.train import steps as S
  from endovla_jax.train.checkpoint import Checkpointer

  res: dict = {"devices": len(jax.devices())}
  model, batch, grpo_batch = _model_and_batch()
  graphdef, tr, rng, frozen = nnx.split(model, nnx.LoRAParam, nnx.RngState, ...)
  L.set_lora_enabled(model, False)
  graphdef_ref = nnx.split(model, nnx.LoRAParam, nnx.RngState, ...)[0]
  L.set_lora_enabled(model, True)
  copy = lambda t: jax.tree.map(lambda x: np.array(x, copy=True), t)
  state0 = copy((tr, rng, frozen))
  tx, _ = S.make_optimizer(1e-2, "constant", 10, grad_clip=1.0)
  plan222 = SH.plan_from_config(SH.MeshConfig(data=2, fsdp=2, tensor=2))
  plan1 = SH.plan_from_config(SH.MeshConfig(), devices=jax.devices()[:1])

  # SFT: one device, a 1-device mesh, the (2, 2, 2) mesh.
  ref_losses, ref_tr, ref_opt = _steps(graphdef, tx, S.sft_loss, copy(state0), batch, None)
  one_losses, one_tr, _ = _steps(graphdef, tx, S.sft_loss, copy(state0), batch, plan1)
  losses, tr222, opt222 = _steps(graphdef, tx, S.sft_loss, copy(state0), batch, plan222)
  res["sft"] = {"ref_losses": ref_losses, "losses": losses, "adapter_max_diff": _max_diff(ref_tr, tr222),
                "opt_max_diff": _max_diff(ref_opt, opt222), "one_device_mesh_losses": one_losses,
                "one_device_mesh_adapter_max_diff": _max_diff(ref_tr, one_tr)}
  np.savez(os.path.join(out_dir, "ref_adapters.npz"), **_flat(ref_tr))
  # Shardings the step returned, by parameter path.
  flat = {SH.path_str(p): x for p, x in jax.tree_util.tree_flatten_with_path((tr222, opt222))[0]}
  res["out_specs"] = {k: _spec(x) for k, x in flat.items() if "layers/0/self_attn/q_proj" in k}
  res["frozen_specs"] = {SH.path_str(p): _spec(x) for p, x in jax.tree_util.tree_flatten_with_path(
      plan222.put_state(frozen))[0]}

  # GRPO: reference log-probs (adapters off) and one clipped-surrogate update, sharded vs one device.
  state = copy(state0)
  ref_logp = np.asarray(S.sequence_logprobs(graphdef_ref, jax.device_put(state), jax.device_put(grpo_batch)))
  placed, placed_batch = plan222.put_state(state), plan222.put_batch(grpo_batch)
  logp222 = S.sequence_logprobs(graphdef_ref, placed, placed_batch, plan=plan222)
  res["ref_logp_max_diff"] = float(np.max(np.abs(ref_logp - np.asarray(logp222))))
  res["ref_logp_spec"] = _spec(logp222)
  gb = dict(grpo_batch, ref_logp_bt=ref_logp)
  loss_fn = lambda m, b: S.grpo_loss(m, b, beta=0.04, eps_low=0.2, eps_high=None, aggregation="grpo",
                                     max_completion_length=6)
  g_ref, g_tr_ref, _ = _steps(graphdef, tx, loss_fn, copy(state0), gb, None, n=1)
  g_losses, g_tr, _ = _steps(graphdef, tx, loss_fn, copy(state0), gb, plan222, n=1)
  res["grpo"] = {"ref_losses": g_ref, "losses": g_losses, "adapter_max_diff": _max_diff(g_tr_ref, g_tr)}

  # Sampler: greedy completions of the left-padded prompts, rows split over the mesh.
  prompt = {k: v for k, v in batch.items() if k != "loss_mask_bt"}
  prompt["attention_mask_bt"] = np.ones_like(prompt["attention_mask_bt"])  # left-padded: every last token real
  sampling = SamplingConfig(max_new_tokens=4, temperature=0.0)
  merged = nnx.merge(graphdef, *copy(state0))
  one, eight = Sampler(merged, sampling), Sampler(merged, sampling, plan=plan222)
  out1, out8 = one(prompt, jax.random.key(0)), eight(prompt, jax.random.key(0))
  res["sampler"] = {"pack_weights": [one.pack_weights, eight.pack_weights],
                    "tokens_equal": bool(np.array_equal(np.asarray(out1.tokens_bn), np.asarray(out8.tokens_bn))),
                    "logprob_max_diff": float(np.max(np.abs(np.asarray(out1.logprobs_bn) -
                                                            np.asarray(out8.logprobs_bn)))),
                    "tokens_spec": _spec(out8.tokens_bn)}
  # The KV cache stacked by layer (the default is one array per layer), under the plan: the one-device completions.
  stacked = Sampler(merged, SamplingConfig(max_new_tokens=4, temperature=0.0, cache_layout="stacked"),
                    plan=plan222)(prompt, jax.random.key(0))
  res["sampler"]["stacked_tokens_equal"] = bool(np.array_equal(np.asarray(out1.tokens_bn),
                                                               np.asarray(stacked.tokens_bn)))
  res["sampler"]["stacked_logprob_max_diff"] = float(np.max(np.abs(np.asarray(out1.logprobs_bn) -
                                                                   np.asarray(stacked.logprobs_bn))))
  # Constrained to a 4-token alphabet (the loop's logits of those rows of the sharded embedding only, the model's
  # log-probs after the loop), on one device and on the mesh, against the same constraint over the vocabulary.
  alphabet = np.asarray([3, 7, 11, EOS], np.int32)
  table_sv = np.full((1, VOCAB), -1, np.int32)
  table_sv[0, alphabet] = 0
  over = lambda table, vocab_a=None: Constraint(jnp.asarray(table), jnp.zeros((ROWS,), jnp.int32),  # noqa: E731
                                                lambda t, st: t[st] >= 0, lambda t, st, tok: t[st, tok],
                                                vocab_a=vocab_a)
  by_alphabet = over(table_sv[:, alphabet], jnp.asarray(alphabet))
  outs = [one(prompt, jax.random.key(0), constraint=over(table_sv)), one(prompt, jax.random.key(0),
          constraint=by_alphabet), eight(prompt, jax.random.key(0), constraint=by_alphabet)]
  res["sampler"]["alphabet_tokens_equal"] = [bool(np.array_equal(np.asarray(outs[0].tokens_bn),
                                                                 np.asarray(o.tokens_bn))) for o in outs[1:]]
  res["sampler"]["alphabet_logprob_max_diff"] = max(
      float(np.max(np.abs(np.asarray(outs[0].logprobs_bn) - np.asarray(o.logprobs_bn)))) for o in outs[1:])
  live = np.asarray(outs[2].mask_bn) > 0  # past a row's EOS: pad tokens
  res["sampler"]["alphabet_tokens_in_it"] = bool(np.isin(np.asarray(outs[2].tokens_bn)[live], alphabet).all())

  # Checkpoint: saved from a (4, 2) data x fsdp mesh, restored onto a (1, 8) one.
  plan42 = SH.plan_from_config(SH.MeshConfig(data=4, fsdp=2))
  plan18 = SH.plan_from_config(SH.MeshConfig(data=1, fsdp=8))
  saved = plan42.put_state((tr222, opt222))
  saved_np = copy(saved)
  ckpt = Checkpointer(os.path.join(out_dir, "ckpt"), keep=1)
  ckpt.save(3, saved, {"step": 3})
  ckpt.wait()
  target = plan18.put_state(jax.tree.map(np.zeros_like, saved_np))
  restored, meta = ckpt.restore(target)
  ckpt.close()
  want = jax.tree.leaves(plan18.state_shardings(saved_np))
  res["checkpoint"] = {
      "max_diff": _max_diff(saved_np, restored), "meta_step": meta["step"],
      "shardings_match_target": all(x.sharding == s for x, s in zip(jax.tree.leaves(restored), want)),
      "saved_specs_q_lora_a": _spec(saved[0]["language_model"]["layers"][0]["self_attn"]["q_proj"]["lora"]
                                    ["lora_a"][...]),
      "restored_specs_q_lora_a": _spec(restored[0]["language_model"]["layers"][0]["self_attn"]["q_proj"]["lora"]
                                       ["lora_a"][...]),
      "restored_mesh": dict(restored[0]["language_model"]["layers"][0]["self_attn"]["q_proj"]["lora"]["lora_a"][...]
                            .sharding.mesh.shape)}
  # Closed loop: a batch of oracle episodes with the env rows split over the mesh vs on one device.
  from endovla_jax.eval import closed_loop as CL
  from endovla_jax.sim import env as E
  env = E.make_env("pp", render={"height": 32, "width": 32})
  keys = jax.random.split(jax.random.key(1), ROWS)
  ref, sharded = (CL.rollout_baseline(env, "oracle", keys, 5, plan=p) for p in (None, plan222))
  actions, _, recs = CL._baseline_fn(env, "oracle", 5, 0, 0, plan222)(plan222.put_leading(keys), jax.random.key(0))
  res["closed_loop"] = {"dist_max_diff": float(np.max(np.abs(ref.dist - sharded.dist))),
                        "actions_equal": bool(np.array_equal(ref.actions, sharded.actions)),
                        "moved": float(np.max(np.abs(ref.dist[-1] - ref.dist[0]))),
                        "actions_spec": _spec(actions), "dist_spec": _spec(recs["dist"])}
  with open(os.path.join(out_dir, "results.json"), "w") as f:
    json.dump(res, f, indent=1)


def multihost_worker(out_dir: str) -> None:
  """One of two processes: initialise from the environment, two SFT steps on the global (2, 2, 2) mesh from
  host data every process holds, gather the adapters, save a checkpoint and restore it onto a (1, 8) mesh."""
  import jax
  jax.config.update("jax_cpu_collectives_implementation", "gloo")
  _compilation_cache()
  from flax import nnx

  from endovla_jax import sharding as SH
  from endovla_jax.train import steps as S
  from endovla_jax.train.checkpoint import Checkpointer

  started = SH.initialize_distributed(None)
  model, batch, _ = _model_and_batch()
  graphdef, tr, rng, frozen = nnx.split(model, nnx.LoRAParam, nnx.RngState, ...)
  tx, _ = S.make_optimizer(1e-2, "constant", 10, grad_clip=1.0)
  plan = SH.plan_from_config(SH.MeshConfig(data=2, fsdp=2, tensor=2))
  losses, tr2, opt2 = _steps(graphdef, tx, S.sft_loss, (tr, rng, frozen), batch, plan)
  got, ref = _flat(tr2), np.load(os.path.join(out_dir, "ref_adapters.npz"))
  ckpt = Checkpointer(os.path.join(out_dir, "ckpt_multihost"), keep=1)
  ckpt.save(2, (tr2, opt2), {"step": 2})
  ckpt.wait()
  saved = _flat((tr2, opt2))
  target = SH.plan_from_config(SH.MeshConfig(data=1, fsdp=8)).put_state(
      jax.tree.map(lambda x: np.zeros(x.shape, x.dtype), SH.to_host((tr2, opt2))))
  restored, _ = ckpt.restore(target)
  ckpt.close()
  back = _flat(restored)
  res = {"initialized": started, "processes": jax.process_count(), "devices": len(jax.devices()),
         "local_devices": len(jax.local_devices()), "losses": losses,
         "adapter_max_diff": max(float(np.max(np.abs(got[k] - ref[k]))) for k in ref.files),
         "same_keys": sorted(got) == sorted(ref.files),
         "restore_max_diff": max(float(np.max(np.abs(back[k] - saved[k]))) for k in saved)}
  with open(os.path.join(out_dir, f"multihost_{jax.process_index()}.json"), "w") as f:
    json.dump(res, f)


# ------------------------------------------------------------------------------------------------ the tests

def _clean_env() -> dict[str, str]:
  drop = ("XLA_FLAGS", "JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")
  return {k: v for k, v in os.environ.items() if k not in drop}


@pytest.fixture(scope="module")
def worker_dir(tmp_path_factory):
  out = tmp_path_factory.mktemp("sharding")
  proc = subprocess.run([sys.executable, __file__, str(out)], env=_clean_env(), capture_output=True, text=True,
                        timeout=600)
  assert proc.returncode == 0, proc.stderr[-4000:]
  return out


@pytest.fixture(scope="module")
def mesh_results(worker_dir):
  return json.loads((worker_dir / "results.json").read_text())


@pytest.fixture(scope="module")
def multihost_results(worker_dir):
  import socket
  with socket.socket() as s:
    s.bind(("localhost", 0))
    port = s.getsockname()[1]
  procs = [subprocess.Popen([sys.executable, __file__, str(worker_dir), "--multihost"], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True,
                            env=dict(_clean_env(), JAX_COORDINATOR_ADDRESS=f"localhost:{port}",
                                     JAX_NUM_PROCESSES="2", JAX_PROCESS_ID=str(i))) for i in range(2)]
  try:
    logs = [p.communicate(timeout=600)[0] for p in procs]
  finally:
    for p in procs:
      p.kill()
  for p, log in zip(procs, logs):
    assert p.returncode == 0, log[-4000:]
  return [json.loads((worker_dir / f"multihost_{i}.json").read_text()) for i in range(2)]


def test_worker_saw_eight_devices(mesh_results):
  assert mesh_results["devices"] == 8


def test_sft_step_on_2x2x2_mesh_matches_one_device(mesh_results):
  r = mesh_results["sft"]
  np.testing.assert_allclose(r["losses"], r["ref_losses"], rtol=TOL, atol=TOL)
  assert r["losses"][1] != r["losses"][0]  # the adapters moved
  assert r["adapter_max_diff"] < TOL and r["opt_max_diff"] < TOL


def test_one_device_mesh_is_the_single_device_computation(mesh_results):
  r = mesh_results["sft"]
  np.testing.assert_allclose(r["one_device_mesh_losses"], r["ref_losses"], rtol=1e-6)
  assert r["one_device_mesh_adapter_max_diff"] < 1e-6


def test_grpo_step_on_2x2x2_mesh_matches_one_device(mesh_results):
  assert mesh_results["ref_logp_max_diff"] < TOL
  assert mesh_results["ref_logp_spec"] == [["data", "fsdp"], None]
  r = mesh_results["grpo"]
  np.testing.assert_allclose(r["losses"], r["ref_losses"], rtol=TOL, atol=TOL)
  assert r["adapter_max_diff"] < TOL


def test_parameter_and_optimizer_shardings_follow_the_rules(mesh_results):
  """Written out from the rules: kernels (in, out) = (embed -> fsdp, heads -> tensor); LoRA A (embed, rank),
  B (rank, heads); Adam moments as their parameter, its step counter replicated."""
  s = mesh_results["out_specs"]
  q = "language_model/layers/0/self_attn/q_proj"
  assert s[f"0/{q}/lora/lora_a/value"] == ["fsdp", None]
  assert s[f"0/{q}/lora/lora_b/value"] == [None, "tensor"]
  for moment in ("mu", "nu"):
    mom = [k for k in s if f"/{moment}/{q}/lora/lora_b" in k]
    assert mom and all(s[k] == [None, "tensor"] for k in mom)
  f = mesh_results["frozen_specs"]
  assert f[f"{q}/kernel/value"] == ["fsdp", "tensor"]
  assert f[f"{q}/bias/value"] == ["tensor"]
  assert f["language_model/layers/0/self_attn/o_proj/kernel/value"] == ["tensor", "fsdp"]
  assert f["language_model/layers/0/mlp/down_proj/kernel/value"] == ["tensor", "fsdp"]
  assert f["language_model/embed_tokens/embedding/value"] == ["tensor", "fsdp"]
  assert f["language_model/layers/0/input_layernorm/weight/value"] == [None]
  assert f["visual/blocks/0/attn/qkv/kernel/value"] == ["fsdp", None]
  assert f["visual/merger/mlp_0/kernel/value"] == ["fsdp", "tensor"]


def test_sampler_sharded_over_rows_gives_the_same_completions(mesh_results):
  r = mesh_results["sampler"]
  assert r["pack_weights"] == ["vectors", "none"]  # "auto": the 1-D weights stacked on one device only
  assert r["tokens_equal"] and r["logprob_max_diff"] < TOL
  assert r["tokens_spec"][0] == ["data", "fsdp"]
  assert r["stacked_tokens_equal"] and r["stacked_logprob_max_diff"] < TOL
  # over a grammar's alphabet, on one device and on the mesh: the vocabulary-wide constraint's tokens
  assert r["alphabet_tokens_equal"] == [True, True] and r["alphabet_logprob_max_diff"] < TOL
  assert r["alphabet_tokens_in_it"]


def test_checkpoint_saved_on_4x2_restores_on_1x8(mesh_results):
  r = mesh_results["checkpoint"]
  assert r["max_diff"] == 0.0 and r["meta_step"] == 3
  assert r["shardings_match_target"]
  assert r["saved_specs_q_lora_a"] == ["fsdp", None] and r["restored_specs_q_lora_a"] == ["fsdp", None]
  assert r["restored_mesh"] == {"data": 1, "fsdp": 8, "tensor": 1}


def test_closed_loop_envs_split_over_the_mesh_match_one_device(mesh_results):
  r = mesh_results["closed_loop"]
  assert r["moved"] > 1.0  # the oracle did steer
  assert r["dist_max_diff"] < 1e-3 and r["actions_equal"]
  assert r["actions_spec"] == [None, ["data", "fsdp"]] and r["dist_spec"] == [None, ["data", "fsdp"]]


def test_two_processes_train_on_one_global_mesh_and_checkpoint(multihost_results, mesh_results):
  """Two processes x 4 devices started from the cluster variables: the same losses and adapters as one device,
  and a checkpoint written by both restores onto another mesh."""
  for r in multihost_results:
    assert r["initialized"] and r["processes"] == 2 and r["devices"] == 8 and r["local_devices"] == 4
    np.testing.assert_allclose(r["losses"], mesh_results["sft"]["ref_losses"], rtol=TOL, atol=TOL)
    assert r["same_keys"] and r["adapter_max_diff"] < TOL
    assert r["restore_max_diff"] == 0.0


# In-process: spec arithmetic on an AbstractMesh (no devices needed).

@pytest.fixture(scope="module")
def plan222():
  from jax.sharding import AbstractMesh

  from endovla_jax import sharding as SH
  return SH.ShardingPlan.create(AbstractMesh((2, 4, 2), SH.MESH_AXES))


def test_non_dividing_dimensions_fall_back_to_replication(plan222):
  from jax.sharding import PartitionSpec as P
  assert plan222.spec(("batch", None), (16, 3)) == P(("data", "fsdp"), None)
  assert plan222.spec(("batch", None), (4, 3)) == P("data", None)       # data divides, data x fsdp does not
  assert plan222.spec(("batch", None), (3, 3)) == P(None, None)
  assert plan222.spec(("embed", "kv_heads"), (128, 3)) == P("fsdp", None)
  assert plan222.spec(("batch", "embed"), (8, 8)) == P(("data", "fsdp"), None)  # fsdp already used


def test_batch_axes_come_from_the_shape_suffix():
  from endovla_jax.sharding import batch_logical_axes
  assert batch_logical_axes("input_ids_bt", 2) == ("batch", None)
  assert batch_logical_axes("position_ids_3bt", 3) == (None, "batch", None)
  assert batch_logical_axes("pixel_values_np", 3) == ("batch", None, None)
  assert batch_logical_axes("advantages_b", 1) == ("batch",)


def test_every_model_parameter_has_a_rule():
  """A parameter added to the model without a rule would silently stay replicated on every device."""
  import jax
  from flax import nnx

  from endovla_jax.model import config as C
  from endovla_jax.model import lora as L
  from endovla_jax.model.qwen2vl import Qwen2VL
  from endovla_jax.sharding import path_str, param_logical_axes
  cfg = C.tiny(VOCAB, image_token_id=IMG, video_token_id=58, vision_start_token_id=VS, vision_end_token_id=VE,
               eos_token_ids=(EOS, PAD), pad_token_id=PAD, num_layers=1, tie_word_embeddings=False)
  model = Qwen2VL(cfg, rngs=nnx.Rngs(0))
  L.apply_lora(model, L.LoRAConfig(rank=4, alpha=8, train_merger=True), nnx.Rngs(1))
  missing = [(path_str(p), x.shape) for p, x in jax.tree_util.tree_flatten_with_path(nnx.state(model, nnx.Param))[0]
             if param_logical_axes(path_str(p)) is None or len(param_logical_axes(path_str(p))) != len(x.shape)]
  assert not missing


def test_unknown_rules_are_rejected(plan222):
  from jax.sharding import AbstractMesh

  from endovla_jax import sharding as SH
  with pytest.raises(ValueError, match="mesh axes"):
    SH.ShardingPlan.create(AbstractMesh((8,), ("data",)), {"embed": ["fsdpp"]})
  with pytest.raises(KeyError, match="no rule"):
    plan222.spec(("embedd",), (8,))
  with pytest.raises(ValueError, match="devices"):
    SH.mesh_shape(SH.MeshConfig(data=3), 8)
  assert SH.mesh_shape(SH.MeshConfig(data=2, fsdp=-1, tensor=2), 8) == (2, 2, 2)


def test_distributed_start_only_when_the_environment_says_multihost(monkeypatch):
  from endovla_jax import sharding as SH
  for var in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE"):
    monkeypatch.delenv(var, raising=False)
  assert SH.initialize_distributed(None) is False
  monkeypatch.setenv("SLURM_NTASKS", "1")  # a one-task SLURM job is a single process
  assert SH.initialize_distributed(None) is False
  monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "localhost:1")
  assert SH.initialize_distributed(False) is False  # forced off


if __name__ == "__main__":
  (multihost_worker if "--multihost" in sys.argv else worker)(sys.argv[1])
