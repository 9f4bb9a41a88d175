"""`python -m endovla_jax.evaluate checkpoint=<run dir> | policy=oracle|random|base [task=pp|ar|cc|all] ...`

Closed-loop evaluation in the simulator, the paper's section 5.4 at scale: for each task, `episodes` episodes
(default 30 PP/AR, 10 CC as the paper; thousands on a GPU) of the chosen policy, next to the oracle and random
baselines; with a checkpoint, also the offline metrics on the held-out split of its dataset. Writes into the
Hydra run directory: metrics.json (per policy and task), table.md (paper Tables 2/3 layout), plots of the
distance to the FR over steps and SR vs step budget, and annotated rollout videos (mp4).

Zero-shot general scenes (paper Table 4): `task=corl|fruit|hole|general` (10 episodes of 200 steps by default);
table.md then has the Table 4 layout. A model policy runs through the failsafe (`failsafe.enabled`, default on;
`failsafe_compare=true` also runs it without, as the row "model (no failsafe)"). The sweep
`python -m endovla_jax.evaluate -m --config-dir sweeps +experiment=table4 checkpoint=<sft>,<rft>,<dft>` and
`python -m endovla_jax.train.collect multirun/<date>/<time> --table table4` give the table for three checkpoints.
"""

from __future__ import annotations


# MJX compiles pathologically slowly on CPU with XLA's fusion emitters (endovla_jax.xla_flags); set before jax starts.
from endovla_jax.xla_flags import set_mjx_cpu_flags  # noqa: E402

set_mjx_cpu_flags()

import dataclasses  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
from pathlib import Path
from typing import Optional

import hydra
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from omegaconf import OmegaConf

from endovla_jax.eval.failsafe import FailsafeConfig  # noqa: E402
from endovla_jax.sharding import MeshConfig, ShardingPlan, is_primary  # noqa: E402

log = logging.getLogger("endovla_jax.evaluate")
DEFAULT_EPISODES = {"pp": 30, "ar": 30, "cc": 10, "corl": 10, "fruit": 10, "hole": 10}
TASK_SETS = {"all": ("pp", "ar", "cc"), "general": ("corl", "fruit", "hole")}
TASK_ORDER = ("pp", "ar", "cc", "corl", "fruit", "hole")  # a task's index seeds its episodes
NO_FAILSAFE = "model (no failsafe)"


@dataclasses.dataclass
class EvaluateConfig:
  checkpoint: Optional[str] = None       # a training run directory (its last phase's weights/adapters)
  policy: str = "model"                  # model (needs checkpoint) | base (untrained model.path/tiny) | oracle | random
  baselines: list[str] = dataclasses.field(default_factory=lambda: ["oracle", "random"])
  task: str = "pp"                       # pp | ar | cc | all | corl | fruit | hole | general
  prompt: str = "ia"                     # the prompt type the policy answers in the loop: ia | ib | id
  episodes: Optional[int] = None         # per task; None = the paper's 30 (PP/AR) / 10 (CC, general scenes)
  max_steps: Optional[int] = None        # per episode; None = 30 (PP/AR) / 200 (CC, general scenes)
  hold_steps: Optional[int] = None       # general scenes: k steps in the FR complete a target (None: env default 3)
  failsafe: FailsafeConfig = dataclasses.field(default_factory=FailsafeConfig)  # model policy only
  failsafe_compare: bool = False         # with the failsafe on, also run the model without it
  render_size: int = 400
  render_shader: str = "xla"             # xla | pallas (sim/render.py RenderConfig.shader; pallas: one GPU kernel)
  latency_steps: int = 0                 # env steps the policy "thinks" while the scene moves (see closed_loop)
  tissue_motion: bool = False            # breathing motion of the wall and targets
  videos: int = 2                        # annotated rollouts saved per policy and task
  offline: bool = True                   # with a checkpoint: offline metrics on its held-out split
  seed: int = 0
  target_names: dict[str, str] = dataclasses.field(
      default_factory=lambda: {"pp": "sphere polyp", "ar": "abnormal region", "cc": "black circular marker"})
  model_path: Optional[str] = None       # policy=base: a local HF checkpoint (default: the tiny preset)
  mesh: MeshConfig = dataclasses.field(default_factory=MeshConfig)  # envs and sampler rows split over devices


ConfigStore.instance().store(name="evaluate_schema", node=EvaluateConfig)


def load_run_policy(run_dir: Path, plan: ShardingPlan | None = None):
  """(Policy, the run's TrainConfig) from a finished training run directory: its last phase's full weights or
  PEFT adapters on the base model."""
  from flax import nnx

  from endovla_jax.model import lora as L
  from endovla_jax.model.processor import Processor
  from endovla_jax.policy import Policy
  from endovla_jax.train import config as C, pipeline
  C.register()
  cfg = OmegaConf.merge(OmegaConf.structured(C.TrainConfig), OmegaConf.load(run_dir / "config.yaml"))
  tcfg = C.to_dataclass(cfg)
  for phase in ("rft", "sft"):
    full, adapters = run_dir / "model" / phase, run_dir / "adapters" / phase
    if (full / "config.json").exists():
      return Policy.from_pretrained(str(full), **C.load_options(tcfg.model), plan=plan), tcfg
    if (adapters / "adapter_model.safetensors").exists():
      base_dir = pipeline.resolve_model_dir(tcfg)
      if phase == "rft" and (run_dir / "model" / "sft" / "config.json").exists():
        base_dir = run_dir / "model" / "sft"  # rft adapters sit on a fully fine-tuned sft model
      elif phase == "rft" and tcfg.init_from and (Path(tcfg.init_from) / "model" / "sft" / "config.json").exists():
        base_dir = Path(tcfg.init_from) / "model" / "sft"
      from endovla_jax.model.hf_io import load_pretrained
      model, _ = load_pretrained(str(base_dir), **C.load_options(tcfg.model))
      L.load_peft(model, str(adapters), rngs=nnx.Rngs(0))
      return Policy(model, Processor.from_dir(base_dir, max_pixels=tcfg.model.max_pixels), plan=plan), tcfg
  raise FileNotFoundError(f"{run_dir}: no model/<phase>/config.json or adapters/<phase>/ (not a finished run?)")


def run(cfg: EvaluateConfig, out_dir: Path) -> dict:
  import jax

  from endovla_jax.eval import closed_loop as CL
  from endovla_jax.eval import report
  from endovla_jax.sim import env as E

  from endovla_jax.data.prompts import GENERAL_TARGET_NAMES
  from endovla_jax.sim import general as G

  tasks = TASK_SETS.get(cfg.task, (cfg.task,))
  if any(t not in TASK_ORDER for t in tasks):
    raise ValueError(f"task={cfg.task!r}: expected one of {list(TASK_ORDER) + list(TASK_SETS)}")
  if cfg.prompt not in ("ia", "ib", "id"):
    raise ValueError(f"prompt={cfg.prompt!r}: the closed loop needs one prompt type: ia, ib or id")
  from endovla_jax.sharding import plan_from_config
  plan = plan_from_config(cfg.mesh)
  policy, tcfg = None, None
  if cfg.policy == "model":
    if not cfg.checkpoint:
      raise ValueError("policy=model needs checkpoint=<training run directory> (or use policy=base|oracle|random)")
    policy, tcfg = load_run_policy(Path(cfg.checkpoint).expanduser(), plan)
  elif cfg.policy == "base":
    from endovla_jax.model.tiny import ensure_tiny_checkpoint
    from endovla_jax.policy import Policy
    path = cfg.model_path or str(ensure_tiny_checkpoint(Path("~/.cache/endovla_jax/models").expanduser()))
    policy = Policy.from_pretrained(path, plan=plan)
  elif cfg.policy not in ("oracle", "random"):
    raise ValueError(f"policy={cfg.policy!r}: expected model, base, oracle or random")
  names = [cfg.policy] + [b for b in cfg.baselines if b != cfg.policy]
  model_runs = {}  # name -> the failsafe setting of a model-policy run
  if cfg.policy in ("model", "base"):
    model_runs = {cfg.policy: cfg.failsafe}
    if cfg.failsafe.enabled and cfg.failsafe_compare:
      model_runs[NO_FAILSAFE] = dataclasses.replace(cfg.failsafe, enabled=False)
      names.insert(1, NO_FAILSAFE)

  results: dict[str, dict[str, dict[str, float]]] = {n: {} for n in names}
  for task in tasks:
    general = task in G.SEQUENCES
    env_over = {"render": {"height": cfg.render_size, "width": cfg.render_size, "shader": cfg.render_shader}}
    if cfg.max_steps is not None:
      env_over["max_steps"] = cfg.max_steps
    if general and cfg.hold_steps is not None:
      env_over["hold_steps"] = cfg.hold_steps
    if not cfg.tissue_motion and not general:
      env_over["scene"] = {"motion_amp": 0.0}
    env = E.make_env(task, **env_over)
    hold = env.cfg.hold_steps if general else None
    target_name = GENERAL_TARGET_NAMES[task] if general else cfg.target_names[task]
    episodes = cfg.episodes or DEFAULT_EPISODES[task]
    keys = jax.random.split(jax.random.fold_in(jax.random.key(cfg.seed), TASK_ORDER.index(task)), episodes)
    trajs = {}
    for name in names:
      log.info("%s: %d episodes of %s (%d steps max)", task, episodes, name, env.cfg.episode_steps)
      if name in ("oracle", "random"):
        traj = CL.rollout_baseline(env, name, keys, env.cfg.episode_steps, latency_steps=cfg.latency_steps,
                                   n_video=cfg.videos, seed=cfg.seed, plan=plan)
      else:
        actor = CL.ModelPolicy(policy, cfg.prompt, target_name)
        traj = CL.rollout_policy(env, actor.act, keys, env.cfg.episode_steps, latency_steps=cfg.latency_steps,
                                 n_video=cfg.videos, failsafe=model_runs[name], plan=plan)
      rows = CL.trajectory_metrics(task, traj, env.num_targets, hold)
      results[name][task] = CL.summarize(rows)
      trajs[name] = traj
      if is_primary():
        report.write_videos(traj, env.cfg.fr_radius_px, out_dir / "videos", f"{task}_{name.replace(' ', '_')}")
      log.info("%s/%s: %s", task, name, json.dumps({k: round(v, 3) for k, v in results[name][task].items()}))
    if is_primary():
      report.plot_distance_and_budget(trajs, task, env.cfg.fr_radius_px, out_dir / f"closed_loop_{task}.png",
                                      env.num_targets)

  out = {"closed_loop": results, "prompt": cfg.prompt, "latency_steps": cfg.latency_steps,
         "failsafe": {n: dataclasses.asdict(f) for n, f in model_runs.items()}}
  if cfg.policy == "model" and cfg.offline and tcfg is not None:
    out["offline"] = offline(out_dir, dataclasses.replace(tcfg, mesh=cfg.mesh), policy)  # this machine's mesh
  table = ""
  if any(t not in G.SEQUENCES for t in tasks):
    table += report.table_markdown(results, cfg.prompt)
  if any(t in G.SEQUENCES for t in tasks):
    table += report.table4_markdown(results)
  if is_primary():
    (out_dir / "metrics.json").write_text(json.dumps(out, indent=2, default=float))
    (out_dir / "table.md").write_text(table)
    print(table)
  return out


def offline(out_dir: Path, tcfg, policy) -> dict:
  """Offline metrics (IoU, PR, format validity, confusion) of the checkpoint on its run's held-out split
  (predictions.jsonl goes to `out_dir`)."""
  from endovla_jax.train import pipeline
  ctx = pipeline.build(dataclasses.replace(tcfg, resume=False), out_dir)
  try:
    return pipeline.evaluate_split(ctx, policy.model)
  finally:
    ctx.metrics.close()


@hydra.main(version_base="1.3", config_path="../conf", config_name="evaluate")
def main(cfg) -> None:
  logging.getLogger("endovla_jax").setLevel(logging.INFO)
  for noisy in ("absl", "matplotlib"):
    logging.getLogger(noisy).setLevel(logging.WARNING)
  from endovla_jax.sharding import initialize_distributed
  initialize_distributed(cfg.mesh.distributed)  # several hosts: before any other JAX use
  out = Path(HydraConfig.get().runtime.output_dir)
  if is_primary():
    (out / "config.yaml").write_text(OmegaConf.to_yaml(cfg))
  run(OmegaConf.to_object(cfg), out)


if __name__ == "__main__":
  main()
