"""Training the learned sparse-structure generator: ``python -m matisse_jax.app.training``.

Reproduces the shipped weights (``bridges/weights/learned-small.pt``) from a
fixed seed in about an hour on a 2-core CPU (measured: 6.5 min rendering, 54.6 min
training). The recipe:

* data, and only this data (:data:`TRAINING_YCB` and procedural solids,
  :mod:`matisse_jax.sim.shapes`): ``--shapes`` procedural solids (random
  primitives, unions, differences, superquadrics, extrusions at random poses
  and anisotropic scales) at sizes of 6 to 30 cm, and the 13 allowed YCB
  objects at ``--ycb-poses`` random rotations each (half upright with a
  random yaw, half fully random). No other mesh enters training: the 30
  single-object dev meshes and the 21 YCB-V objects stay unseen;
* every shape is voxelized like the simulator's truth (64^3, ``"surface"``)
  and seen from ``--views`` cameras drawn like the candidate sets (a cube
  grid around it, a spherical cap above it, a sphere), 256 x 256 at 60
  degrees, rendered by Embree as 64 x 64 crops
  (:func:`~matisse_jax.sim.generator_views.generator_view`);
* every step draws ``--batch`` shapes and for each 1 to 8 of its views; the
  loss is binary cross-entropy plus soft Dice of the 64^3 occupancy logits;
  AdamW with a linear warm-up and a cosine decay;
* ``--validation`` held-out procedural solids (another seed stream) report
  the loss and IoU at the end; they never enter training.

``--architecture learned-grounded`` trains :class:`bridges.grounded.GroundedGenerator`
(weights ``bridges/weights/learned-grounded.pt``, checkpoints under
``matisse-out/training-learned-grounded``) on the same data with the same
recipe, plus its self-supervised auxiliary loss (``--auxiliary-weight``, 0.5:
per view, the sub-cells that view's depth observed, from the input views
alone); ``--model KEY=VALUE`` sets its constructor arguments (the ablations).
The default command trains and writes ``learned-small`` as before.

The data set is cached (``--cache``, keyed by the data recipe), checkpoints
are written every ``--checkpoint-every`` steps and a run resumes from the
latest one (``--resume``). The weights are saved as fp16 with a JSON
manifest: recipe, steps, final losses, checksum.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np

from matisse_jax.camera import pinhole_intrinsics
from matisse_jax.candidates import cameras_looking_at
from matisse_jax.sim import shapes
from matisse_jax.sim.generator_views import generator_view
from matisse_jax.sim.render import Raycaster
from matisse_jax.sim.scene import CUBE_MARGIN
from matisse_jax.sim.voxelize import load_mesh, voxelize

TRAINING_YCB = (
    "063-b_marbles", "065-b_cups", "065-d_cups", "065-e_cups", "065-g_cups", "065-h_cups",
    "065-i_cups", "065-j_cups", "072-e_toy_airplane", "073-b_lego_duplo", "073-d_lego_duplo",
    "073-e_lego_duplo", "073-g_lego_duplo")
"""The only meshes besides procedural solids that training may use."""

IMAGE_SIZE = 256
FOV_X_DEG = 60.0
MAX_VIEWS = 8
VALIDATION_SEED_OFFSET = 1_000_003


@dataclasses.dataclass(frozen=True)
class DataRecipe:
  """What the data set is made of (its hash keys the cache)."""

  shapes: int = 1200
  ycb_poses: int = 16
  views: int = 8
  seed: int = 0
  crop_size: int = 64

  def key(self) -> str:
    text = json.dumps(dataclasses.asdict(self) | dict(ycb=TRAINING_YCB, version=1),
                      sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _rotation(rng: np.random.Generator, upright: bool) -> np.ndarray:
  if upright:
    angle = rng.uniform(0, 2 * np.pi)
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
  q, r = np.linalg.qr(rng.normal(size=(3, 3)))
  q = q * np.sign(np.diag(r))
  return q if np.linalg.det(q) > 0 else -q


def camera_positions(rng: np.random.Generator, center, edge: float, count: int) -> np.ndarray:
  """[count, 3] camera centres drawn like a candidate set around a cube (world).

  One of: points of a 3 x 3 x 3 grid of a cube 4 to 8 edges across (the
  object setting), a spherical cap of half-angle 30 to 75 degrees above the
  object at 3 to 8 edges (tabletop), a sphere at 3 to 8 edges.
  """
  kind = rng.integers(3)
  if kind == 0:
    steps = np.array([-0.5, 0.0, 0.5]) * rng.uniform(4.0, 8.0) * edge
    grid = np.stack(np.meshgrid(steps, steps, steps, indexing="ij"), -1).reshape(-1, 3)
    grid = grid[np.linalg.norm(grid, axis=-1) > 0]
    offsets = grid[rng.choice(len(grid), size=count, replace=False)]
  else:
    directions = rng.normal(size=(count, 3))
    directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
    if kind == 1:  # a cap around +z: polar angle uniform in area up to the half-angle
      half = np.deg2rad(rng.uniform(30.0, 75.0))
      polar = np.arccos(1.0 - rng.uniform(size=count) * (1.0 - np.cos(half)))
      azimuth = rng.uniform(0, 2 * np.pi, count)
      directions = np.stack([np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth),
                             np.cos(polar)], -1)
    offsets = directions * rng.uniform(3.0, 8.0, (count, 1)) * edge
  return np.asarray(center, np.float64) + offsets


def render_shape(mesh, rng: np.random.Generator, *, views: int, crop_size: int) -> dict:
  """Voxelizes a mesh and renders ``views`` generator crops of it.

  Returns:
    ``occupancy`` [G^3 / 8] uint8 packed bits, ``depth`` [K, S, S] float16,
    ``mask`` / ``known`` [K, S, S] bool, ``pose`` [K, 4, 4] and
    ``intrinsics`` [K, 3, 3] float32 (canonical frame).
  """
  obj = voxelize(mesh, grid_size=64, token_grid=16, margin=CUBE_MARGIN, method="surface")
  raycaster = Raycaster([mesh])
  intrinsics = pinhole_intrinsics(IMAGE_SIZE, IMAGE_SIZE, fov_x_deg=FOV_X_DEG)
  positions = camera_positions(rng, obj.center, obj.edge, views)
  targets = obj.center + rng.normal(size=(views, 3)) * 0.1 * obj.edge
  records = []
  for position, target in zip(positions, targets):
    camera = cameras_looking_at(position[None].astype(np.float32), target.astype(np.float32),
                                intrinsics=intrinsics, width=IMAGE_SIZE, height=IMAGE_SIZE)
    camera = camera.__class__(intrinsics=camera.intrinsics[0],
                              world_from_camera=camera.world_from_camera[0],
                              width=IMAGE_SIZE, height=IMAGE_SIZE)
    records.append(generator_view(raycaster, camera, object_id=0, cube_center=obj.center,
                                  cube_edge=obj.edge, size=crop_size))
  return dict(occupancy=np.packbits(obj.occupancy.reshape(-1)),
              depth=np.stack([r.depth for r in records]).astype(np.float16),
              mask=np.stack([r.mask for r in records]),
              known=np.stack([r.known for r in records]),
              pose=np.stack([r.world_from_camera for r in records]),
              intrinsics=np.stack([r.intrinsics for r in records]))


def _shape_mesh(index: int, recipe: DataRecipe, seed: int, procedural_only: bool):
  """The mesh of data-set entry ``index`` and its generator (one stream per entry)."""
  rng = np.random.default_rng([seed, index])
  if procedural_only or index < recipe.shapes:
    mesh, description = shapes.procedural_mesh(rng, size=rng.uniform(0.06, 0.3))
    return mesh, description, rng
  name = TRAINING_YCB[(index - recipe.shapes) % len(TRAINING_YCB)]
  mesh = load_mesh(name)
  rotation = np.eye(4)
  rotation[:3, :3] = _rotation(rng, upright=index % 2 == 0)
  mesh.apply_transform(rotation)
  return mesh, name, rng


def _entry(args) -> dict:
  index, recipe, seed, procedural_only = args
  mesh, description, rng = _shape_mesh(index, recipe, seed, procedural_only)
  record = render_shape(mesh, rng, views=recipe.views, crop_size=recipe.crop_size)
  record["name"] = description
  return record


def build_dataset(recipe: DataRecipe, *, count: int | None = None, seed: int | None = None,
                  procedural_only: bool = False, workers: int = 2, progress: bool = True,
                  label: str = "data") -> dict[str, np.ndarray]:
  """Renders a data set (every entry from its own seeded stream; order-independent).

  Args:
    recipe: the :class:`DataRecipe`.
    count: entries (default: the recipe's procedural shapes plus its YCB poses).
    seed: the stream seed (default the recipe's).
    procedural_only: only procedural solids (the validation set).
    workers: processes rendering in parallel.
    progress: a tqdm bar on stderr.
    label: the bar's label.

  Returns:
    Stacked arrays (see :func:`render_shape`) and ``names``.
  """
  from tqdm import tqdm  # pylint: disable=import-outside-toplevel

  count = recipe.shapes + recipe.ycb_poses * len(TRAINING_YCB) if count is None else count
  seed = recipe.seed if seed is None else seed
  jobs = [(i, recipe, seed, procedural_only) for i in range(count)]
  bar = dict(total=count, desc=label, disable=not progress, file=sys.stderr, unit="shape",
             dynamic_ncols=True)
  if workers > 1:
    import multiprocessing  # pylint: disable=import-outside-toplevel
    with multiprocessing.get_context("spawn").Pool(workers) as pool:
      records = list(tqdm(pool.imap(_entry, jobs, chunksize=4), **bar))
  else:
    records = [_entry(job) for job in tqdm(jobs, **bar)]
  stacked = {key: np.stack([r[key] for r in records]) for key in records[0] if key != "name"}
  stacked["names"] = np.array([r["name"] for r in records])
  return stacked


def load_or_build(recipe: DataRecipe, cache: Path | None, **options) -> dict[str, np.ndarray]:
  """The data set from the cache (``<cache>/<label>-<recipe key>.npz``), built when missing."""
  label = options.get("label", "data")
  path = None if cache is None else Path(cache) / f"{label}-{recipe.key()}.npz"
  if path is not None and path.is_file():
    with np.load(path) as data:
      return dict(data)
  data = build_dataset(recipe, **options)
  if path is not None:
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(path.name + ".partial.npz")
    np.savez(temporary, **data)
    temporary.replace(path)
  return data


# --- training (torch) ----------------------------------------------------------------


def view_batch(data: dict, index: int, views, device="cpu"):
  """The :class:`bridges.ViewBatch` of views ``views`` of data-set entry ``index``."""
  import torch  # pylint: disable=import-outside-toplevel
  from bridges.protocol import ViewBatch  # pylint: disable=import-outside-toplevel

  views = np.asarray(views)
  mask = torch.from_numpy(data["mask"][index, views]).to(device)
  depth = torch.from_numpy(data["depth"][index, views].astype(np.float32)).to(device)
  return ViewBatch(images=depth[:, None].expand(-1, 3, -1, -1).clamp(0, 1),
                   world_from_camera=torch.from_numpy(data["pose"][index, views]).to(device),
                   intrinsics=torch.from_numpy(data["intrinsics"][index, views]).to(device),
                   masks=mask, depths=depth,
                   known=torch.from_numpy(data["known"][index, views]).to(device))


def target_occupancy(data: dict, index: int):
  """[64, 64, 64] float32 torch target of entry ``index``."""
  import torch  # pylint: disable=import-outside-toplevel

  bits = np.unpackbits(data["occupancy"][index])[:64 ** 3]
  return torch.from_numpy(bits.reshape(64, 64, 64).astype(np.float32))


def occupancy_loss(logits, target):
  """Binary cross-entropy plus soft Dice of occupancy logits against a 0/1 target."""
  import torch  # pylint: disable=import-outside-toplevel

  bce = torch.nn.functional.binary_cross_entropy_with_logits(logits, target)
  probability = torch.sigmoid(logits)
  dice = 1.0 - (2.0 * (probability * target).sum() + 1.0) / (
      probability.sum() + target.sum() + 1.0)
  return bce + dice


@dataclasses.dataclass(frozen=True)
class TrainRecipe:
  """The optimization (saved in the manifest)."""

  steps: int = 1800
  batch: int = 8
  learning_rate: float = 2e-3
  weight_decay: float = 1e-4
  warmup: int = 100
  seed: int = 0
  model: dict = dataclasses.field(default_factory=dict)
  architecture: str = "learned-small"
  auxiliary_weight: float = 0.0
  attention_lr_scale: float = 1.0
  grounding_weight: float = 0.0
  """Learning-rate factor of the parameters that form the attention logits (the network's
  ``logit_parameter_names``; ``learned-grounded`` only)."""
  """Weight of the network's self-supervised auxiliary loss (``learned-grounded`` only:
  per view, the sub-cells that view's depth observed, from the input views alone)."""
  """Weight of the grounding loss (``learned-grounded`` only): the cross-entropy of each
  view's attention against the patches whose depth put surface points in the token's cube
  (:func:`bridges.grounded.grounding_loss`, from the input views alone)."""


ARCHITECTURES = ("learned-small", "learned-grounded")


def _checkpoint_path(directory: Path) -> Path:
  return Path(directory) / "checkpoint.pt"


def new_model(recipe: TrainRecipe):
  """The untrained network of the recipe's architecture (after its seed is set)."""
  from bridges.learned import architectures  # pylint: disable=import-outside-toplevel

  networks = architectures()
  if recipe.architecture not in networks:
    raise ValueError(f"unknown architecture {recipe.architecture!r} (known: "
                     f"{', '.join(sorted(networks))})")
  return networks[recipe.architecture](**recipe.model)


def step_loss(model, recipe: TrainRecipe, views, target):
  """``(loss, auxiliary loss or None, grounding loss or None)`` of one entry: occupancy
  BCE + Dice, plus the weighted self-supervised losses where the recipe asks for them."""
  if ((recipe.auxiliary_weight <= 0 and recipe.grounding_weight <= 0)
      or not hasattr(model, "training_outputs")):
    return occupancy_loss(model.occupancy_logits(views), target), None, None
  logits, auxiliary, grounding = model.training_outputs(views)
  loss = (occupancy_loss(logits, target) + recipe.auxiliary_weight * auxiliary
          + recipe.grounding_weight * grounding)
  return loss, auxiliary, grounding


def evaluate_set(model, data: dict, *, views_per_entry=(1, 2, 3, 5, 8)) -> dict:
  """Mean loss and IoU over a data set, per view count (the first k views of each entry;
  counts above the entries' views are skipped)."""
  import torch  # pylint: disable=import-outside-toplevel

  results = {}
  count = len(data["depth"])
  with torch.no_grad():
    for k in (k for k in views_per_entry if k <= data["depth"].shape[1]):
      losses, ious = [], []
      for index in range(count):
        logits = model.occupancy_logits(view_batch(data, index, np.arange(k)))
        target = target_occupancy(data, index)
        losses.append(float(occupancy_loss(logits, target)))
        predicted = logits > 0
        truth = target > 0.5
        union = (predicted | truth).sum().item()
        ious.append((predicted & truth).sum().item() / max(union, 1))
      results[str(k)] = dict(loss=float(np.mean(losses)), iou=float(np.mean(ious)))
  return results


def train(data: dict, recipe: TrainRecipe, *, directory: Path, resume: bool = True,
          checkpoint_every: int = 200, progress: bool = True, log=None,
          stop_after: int | None = None):
  """Trains the recipe's network (:class:`bridges.LearnedGenerator` or
  :class:`bridges.grounded.GroundedGenerator`) on ``data``; returns (model, history).

  Checkpoints (model, optimizer, step, RNG states, loss history) go to
  ``directory/checkpoint.pt``; with ``resume`` a run continues from it.
  ``stop_after``: end (with a checkpoint) after this many steps of the
  recipe, to be resumed later.
  """
  import torch  # pylint: disable=import-outside-toplevel
  from tqdm import tqdm  # pylint: disable=import-outside-toplevel
  torch.manual_seed(recipe.seed)
  model = new_model(recipe)
  parameters = model.parameters()
  if recipe.attention_lr_scale != 1.0:
    slow = set(model.logit_parameter_names())
    named = list(model.named_parameters())
    parameters = [dict(params=[p for n, p in named if n not in slow]),
                  dict(params=[p for n, p in named if n in slow],
                       lr=recipe.learning_rate * recipe.attention_lr_scale)]
  optimizer = torch.optim.AdamW(parameters, lr=recipe.learning_rate,
                                weight_decay=recipe.weight_decay)

  def rate(step):
    if step < recipe.warmup:
      return (step + 1) / recipe.warmup
    progress_ = (step - recipe.warmup) / max(recipe.steps - recipe.warmup, 1)
    return 0.05 + 0.95 * 0.5 * (1.0 + np.cos(np.pi * min(progress_, 1.0)))

  scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, rate)
  rng = np.random.default_rng(recipe.seed)
  start, history = 0, []
  path = _checkpoint_path(directory)
  if resume and path.is_file():
    state = torch.load(path, map_location="cpu", weights_only=False)
    if state.get("architecture", "learned-small") != recipe.architecture:
      raise ValueError(f"{path}: a checkpoint of {state.get('architecture', 'learned-small')!r}, "
                       f"not {recipe.architecture!r}; use another --work or --no-resume")
    model.load_state_dict(state["model"])
    optimizer.load_state_dict(state["optimizer"])
    scheduler.load_state_dict(state["scheduler"])
    rng.bit_generator.state = state["numpy_rng"]
    torch.set_rng_state(state["torch_rng"])
    start, history = state["step"], state["history"]
  count = len(data["depth"])
  num_views = data["depth"].shape[1]
  model.train()
  average = history[-1] if history else None
  with tqdm(total=recipe.steps, initial=start, disable=not progress, file=sys.stderr,
            unit="step", dynamic_ncols=True, desc="train") as bar:
    end = recipe.steps if stop_after is None else min(stop_after, recipe.steps)
    for step in range(start, end):
      optimizer.zero_grad(set_to_none=True)
      total, auxiliary_total, grounding_total = 0.0, 0.0, 0.0
      for index in rng.choice(count, size=recipe.batch, replace=False):
        k = int(rng.integers(1, min(MAX_VIEWS, num_views) + 1))
        views = rng.choice(num_views, size=k, replace=False)
        loss, auxiliary, grounding = step_loss(model, recipe, view_batch(data, index, views),
                                               target_occupancy(data, index))
        loss = loss / recipe.batch
        loss.backward()
        total += float(loss.detach())
        if auxiliary is not None:
          auxiliary_total += float(auxiliary.detach()) / recipe.batch
        if grounding is not None:
          grounding_total += float(grounding.detach()) / recipe.batch
      torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
      optimizer.step()
      scheduler.step()
      average = total if average is None else 0.98 * average + 0.02 * total
      history.append(average)
      bar.set_postfix(loss=f"{total:.3f}", ema=f"{average:.3f}")
      bar.update(1)
      if log is not None and (step + 1) % 50 == 0:
        print(f"step {step + 1} loss {total:.4f} ema {average:.4f} auxiliary "
              f"{auxiliary_total:.4f} grounding {grounding_total:.4f} "
              f"{time.strftime('%H:%M:%S')}", file=log, flush=True)
      if (step + 1) % checkpoint_every == 0 or step + 1 == end:
        path.parent.mkdir(parents=True, exist_ok=True)
        temporary = path.with_name(path.name + ".partial")
        torch.save(dict(model=model.state_dict(), optimizer=optimizer.state_dict(),
                        scheduler=scheduler.state_dict(), numpy_rng=rng.bit_generator.state,
                        torch_rng=torch.get_rng_state(), step=step + 1, history=history,
                        architecture=recipe.architecture, model_config=recipe.model),
                   temporary)
        temporary.replace(path)
  model.eval()
  return model, history


def build_parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(prog="python -m matisse_jax.app.training",
                                   description=__doc__.split("\n")[0])
  parser.add_argument("--architecture", choices=ARCHITECTURES, default="learned-small",
                      help="the network: learned-small (bridges.learned) or learned-grounded "
                           "(bridges.grounded)")
  parser.add_argument("--out", default=None,
                      help="weights path (.pt; the manifest goes beside it as .json; default "
                           "bridges/weights/<architecture>.pt)")
  parser.add_argument("--work", default=None,
                      help="checkpoints and the log (default matisse-out/training for "
                           "learned-small, matisse-out/training-<architecture> otherwise)")
  parser.add_argument("--cache", default="~/.cache/matisse_jax/training",
                      help="rendered data sets ('' for none)")
  parser.add_argument("--shapes", type=int, default=DataRecipe.shapes)
  parser.add_argument("--ycb-poses", type=int, default=DataRecipe.ycb_poses)
  parser.add_argument("--views", type=int, default=DataRecipe.views)
  parser.add_argument("--validation", type=int, default=64,
                      help="held-out procedural solids for the final report")
  parser.add_argument("--steps", type=int, default=TrainRecipe.steps)
  parser.add_argument("--batch", type=int, default=TrainRecipe.batch)
  parser.add_argument("--learning-rate", type=float, default=TrainRecipe.learning_rate)
  parser.add_argument("--attention-lr-scale", type=float, default=1.0,
                      help="learning-rate factor of the parameters forming the attention "
                           "logits (learned-grounded)")
  parser.add_argument("--warmup", type=int, default=TrainRecipe.warmup,
                      help="linear warm-up steps")
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--auxiliary-weight", type=float, default=None,
                      help="weight of the self-supervised auxiliary loss (learned-grounded: "
                           "default 0.5; learned-small has none)")
  parser.add_argument("--grounding-weight", type=float, default=0.0,
                      help="weight of the grounding loss on the attention (learned-grounded "
                           "only; 0: off)")
  parser.add_argument("--model", action="append", default=[], metavar="KEY=VALUE",
                      help="a constructor argument of the network (JSON value), e.g. "
                           "fusion='\"mean-max\"' (ablations); repeatable")
  parser.add_argument("--workers", type=int, default=2, help="processes rendering the data")
  parser.add_argument("--tiny", action="store_true",
                      help="a tiny network (the CI check of this script)")
  parser.add_argument("--no-resume", action="store_true", help="ignore an earlier checkpoint")
  parser.add_argument("--checkpoint-every", type=int, default=200)
  parser.add_argument("--no-progress", action="store_true")
  return parser


TINY_MODEL = dict(channels=16, num_heads=2, top_channels=8, decoder_channels=16)
DEFAULT_AUXILIARY_WEIGHT = {"learned-small": 0.0, "learned-grounded": 0.5}
GENERATOR_DESCRIPTION = {
    "learned-small": "LearnedGenerator (bridges.learned): direct 64^3 occupancy predictor",
    "learned-grounded": "GroundedGenerator (bridges.grounded): direct 64^3 occupancy "
                        "predictor whose keys carry the patches' surface points, queries the "
                        "token position only, q/k RMS-normed logits, views fused by their "
                        "evidence, visual-hull ray features only"}
AUXILIARY_DESCRIPTION = (
    "self-supervised from the input views alone: per view, binary cross-entropy of a head on "
    "each token's post-attention state against which of its 4^3 sub-cells that view's depth "
    "observed (bridges.grounded.token_subcell_targets); this loss does not supervise the "
    "attention map, and no visibility enters the evidence")

GROUNDING_DESCRIPTION = (
    "self-supervised from the input views alone: per view, cross-entropy of the head-averaged "
    "attention of each token against the patches whose depth put surface points in the "
    "token's cube (their pixel counts, normalized); tokens with none attend to the class and "
    "register tokens with 0.2 of the mass spread evenly over the patches "
    "(bridges.grounded.grounding_loss). At inference the evidence is read from the attention "
    "alone, by the same hook and formula as every generator")


def _model_options(pairs) -> dict:
  options = {}
  for pair in pairs:
    key, _, value = pair.partition("=")
    try:
      options[key] = json.loads(value)
    except ValueError:
      raise SystemExit(f"training: --model {pair!r}: the value must be JSON") from None
  return options


def main(argv=None) -> int:
  import torch  # pylint: disable=import-outside-toplevel
  from bridges.learned import save_weights  # pylint: disable=import-outside-toplevel
  from bridges.scenes import ball_depth_views  # pylint: disable=import-outside-toplevel

  args = build_parser().parse_args(argv)
  architecture = args.architecture
  out = args.out or f"bridges/weights/{architecture}.pt"
  work_default = ("matisse-out/training" if architecture == "learned-small"
                  else f"matisse-out/training-{architecture}")
  auxiliary_weight = (DEFAULT_AUXILIARY_WEIGHT[architecture] if args.auxiliary_weight is None
                      else args.auxiliary_weight)
  if (auxiliary_weight or args.grounding_weight) and architecture == "learned-small":
    raise SystemExit("training: learned-small has no auxiliary or grounding loss")
  if args.grounding_weight < 0:
    raise SystemExit("training: --grounding-weight must be >= 0")
  for name in ("shapes", "views", "steps", "batch"):
    if getattr(args, name) < 1:
      raise SystemExit(f"training: --{name} must be >= 1")
  if args.ycb_poses < 0 or args.validation < 0:
    raise SystemExit("training: --ycb-poses and --validation must be >= 0")
  if args.batch > args.shapes + args.ycb_poses * len(TRAINING_YCB):
    raise SystemExit("training: --batch must not exceed the data set's shapes")
  torch.set_num_threads(max(torch.get_num_threads(), 1))
  began = time.perf_counter()
  cache = Path(args.cache).expanduser() if args.cache else None
  work = Path(args.work or work_default)
  work.mkdir(parents=True, exist_ok=True)
  data_recipe = DataRecipe(shapes=args.shapes, ycb_poses=args.ycb_poses, views=args.views,
                           seed=args.seed)
  progress = not args.no_progress
  data = load_or_build(data_recipe, cache, workers=args.workers, progress=progress,
                       label="train")
  validation = None
  if args.validation:
    validation_recipe = dataclasses.replace(data_recipe, shapes=args.validation, ycb_poses=0,
                                            seed=args.seed + VALIDATION_SEED_OFFSET)
    validation = load_or_build(validation_recipe, cache, workers=args.workers,
                               procedural_only=True, progress=progress, label="validation")
  data_s = time.perf_counter() - began
  model_options = dict(TINY_MODEL if args.tiny else {}, **_model_options(args.model))
  recipe = TrainRecipe(steps=args.steps, batch=args.batch, learning_rate=args.learning_rate,
                       warmup=args.warmup, seed=args.seed, model=model_options,
                       architecture=architecture, attention_lr_scale=args.attention_lr_scale,
                       auxiliary_weight=auxiliary_weight,
                       grounding_weight=args.grounding_weight)
  if architecture == "learned-small":  # its manifest as before
    recipe_fields = {k: v for k, v in dataclasses.asdict(recipe).items()
                     if k not in ("architecture", "auxiliary_weight", "attention_lr_scale",
                                  "grounding_weight")}
  else:
    recipe_fields = dataclasses.asdict(recipe)
  with open(work / "train.log", "a", encoding="utf-8") as log:
    model, history = train(data, recipe, directory=work, resume=not args.no_resume,
                           checkpoint_every=args.checkpoint_every, progress=progress, log=log)
  train_s = time.perf_counter() - began - data_s
  # Everything below reads the weights as shipped (fp16, loaded as float32).
  model.load_state_dict({name: value.to(torch.float16).to(torch.float32)
                         for name, value in model.state_dict().items()})
  report = evaluate_set(model, validation) if validation is not None else {}
  fixed = model(ball_depth_views(3))
  manifest = dict(
      name=Path(out).stem,
      generator=GENERATOR_DESCRIPTION[architecture],
      command="python -m matisse_jax.app.training " + " ".join(argv or sys.argv[1:]),
      data=dict(dataclasses.asdict(data_recipe), ycb=list(TRAINING_YCB),
                entries=int(len(data["depth"])), procedural=args.shapes,
                held_out="every other mesh: the 30 single-object dev meshes and the 21 YCB-V "
                         "objects never enter training"),
      validation=dict(shapes=args.validation, seed=args.seed + VALIDATION_SEED_OFFSET,
                      per_view_count=report),
      training=recipe_fields,
      final_loss_ema=float(history[-1]), loss_ema_every_100=[float(v) for v in history[99::100]],
      fixed_input=dict(views="bridges.scenes.ball_depth_views(3)",
                       occupied_fraction=float((fixed.occupancy_logits > 0).float().mean()),
                       logits_mean=float(fixed.occupancy_logits.mean()),
                       evidence_sum=float(fixed.evidence.sum())),
      seconds=dict(data=round(data_s, 1), train=round(train_s, 1)),
      torch=torch.__version__)
  if auxiliary_weight:
    manifest["auxiliary_loss"] = dict(weight=auxiliary_weight, what=AUXILIARY_DESCRIPTION)
  if args.grounding_weight:
    manifest["grounding_loss"] = dict(weight=args.grounding_weight,
                                      what=GROUNDING_DESCRIPTION)
  manifest = save_weights(model, out, manifest)
  print(f"training: wrote {out} ({manifest['parameters']} parameters, checksum "
        f"{manifest['checksum'][:12]}); final loss (EMA) {history[-1]:.4f}; data {data_s:.0f} s, "
        f"training {train_s:.0f} s")
  for k, values in report.items():
    print(f"  held-out procedural, {k} views: loss {values['loss']:.4f}, IoU {values['iou']:.3f}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
