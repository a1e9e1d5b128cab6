#!/usr/bin/env bash
# End-to-end check that LagrangeBench 0.2.0 trains on a torchmix export with its default
# configuration, then runs its rollout evaluation (CPU, a few minutes).
#
#   scripts/check-lagrangebench.sh [ENV_DIR] [WORK_DIR]
#
# ENV_DIR (default /tmp/lbenv): a Python 3.10 virtual environment for LagrangeBench, made
# here if missing (PYENV_VERSION=3.10.13 python -m venv; or set LB_PYTHON to a 3.10
# interpreter). WORK_DIR (default /tmp/lbcheck): dataset, export, checkpoints, rollouts.
# TORCHMIX_PYTHON (default: .venv/bin/python of this checkout, else /work/main/.venv, else
# python3) generates the multiphase quickstart dataset and exports it.
#
# Pins (LagrangeBench 0.2.0 needs them to import): numpy<2, jax[cpu]==0.4.29 and
# jaxlib==0.4.29 (its own pins), dm-haiku==0.0.12, jax-sph==0.0.3, ott-jax==0.4.6,
# e3nn-jax==0.20.3, optax==0.1.7, jraph==0.0.6.dev0, torch==2.3.1. LagrangeBench's wheel
# asks for torch==2.3.1+cpu, which exists only on download.pytorch.org; it is installed
# with --no-deps and torch 2.3.1 comes from PyPI (it only uses torch's DataLoader).
# LagrangeBench's main.py is not in its wheel or sdist: the check does what main.py
# does (defaults merged with the config, JAX on CPU, lagrangebench.runner.train_or_infer).
set -uo pipefail

ENV_DIR=${1:-/tmp/lbenv}
WORK=${2:-/tmp/lbcheck}
REPO=$(cd "$(dirname "$0")/.." && pwd)
if [ -z "${TORCHMIX_PYTHON:-}" ]; then
  for p in "$REPO/.venv/bin/python" /work/main/.venv/bin/python; do
    [ -x "$p" ] && TORCHMIX_PYTHON=$p && break
  done
fi
TORCHMIX_PYTHON=${TORCHMIX_PYTHON:-python3}
FRAMES=${LB_FRAMES:-31}   # >= 6 input + 20 rollout frames (valid/test) + margin
STEPS=${LB_STEPS:-20}

fail() { echo "check-lagrangebench: FAIL: $*"; exit 1; }
step() { echo; echo "=== $* ==="; }

step "environment $ENV_DIR"
if [ ! -x "$ENV_DIR/bin/python" ]; then
  if [ -n "${LB_PYTHON:-}" ]; then
    "$LB_PYTHON" -m venv "$ENV_DIR" || fail "cannot create $ENV_DIR with $LB_PYTHON"
  else
    PYENV_VERSION=3.10.13 python -m venv "$ENV_DIR" || fail "cannot create $ENV_DIR"
  fi
fi
PY="$ENV_DIR/bin/python"
"$PY" -c 'import sys; assert sys.version_info[:2] == (3, 10), sys.version' \
  || fail "$ENV_DIR is not Python 3.10"
"$PY" -m pip install -q \
  "numpy<2" "jax[cpu]==0.4.29" "jaxlib==0.4.29" "dm-haiku==0.0.12" "jax-sph==0.0.3" \
  "ott-jax==0.4.6" "e3nn-jax==0.20.3" "optax==0.1.7" "jraph==0.0.6.dev0" "jmp>=0.0.4" \
  "matscipy>=0.8.0" "omegaconf>=2.3.0" "h5py>=3.9.0" "PyYAML>=6.0" "cloudpickle>=2.2.1" \
  "pyvista>=0.42.2" "wandb>=0.15.11" "wget>=3.2" "torch==2.3.1" \
  || fail "pip install of LagrangeBench's dependencies"
"$PY" -m pip install -q --no-deps "lagrangebench==0.2.0" || fail "pip install lagrangebench"
LB_VERSION=$("$PY" -c 'from importlib.metadata import version as v; print(v("lagrangebench"))')
echo "LagrangeBench version: $LB_VERSION"
"$PY" -c 'from importlib.metadata import version as v
for p in ("jax", "jaxlib", "dm-haiku", "jax-sph", "ott-jax", "numpy", "torch", "e3nn-jax", "optax"):
    print(f"  {p} {v(p)}")'
[ "$LB_VERSION" = "0.2.0" ] || fail "expected lagrangebench 0.2.0, got $LB_VERSION"
"$PY" -c 'import lagrangebench, lagrangebench.runner' || fail "import lagrangebench"

step "torchmix dataset (quickstart, multiphase, $FRAMES frames) and export"
rm -rf "$WORK"
mkdir -p "$WORK"
export WARP_CACHE_PATH=${WARP_CACHE_PATH:-/work/main/.venv/warp-cache}
(cd "$REPO" && "$TORCHMIX_PYTHON" -m datagen datasets/quickstart.toml --out "$WORK/src" \
   --device cpu -q --no-previews --set splits.train=4 --set splits.valid=2 \
   --set splits.test=2 --set "simulation.frames=$FRAMES") || fail "generating quickstart"
(cd "$REPO" && "$TORCHMIX_PYTHON" -m torchmix.export lagrangebench "$WORK/src" \
   --out "$WORK/quickstart_lb" -q) || fail "torchmix export lagrangebench"

step "LagrangeBench reads the export; pad rows get no edges from its neighbour list"
(cd "$WORK" && JAX_PLATFORMS=cpu "$PY" - "$WORK/quickstart_lb" <<'EOF'
import sys
import jax
import numpy as np
from jax import config
config.update("jax_enable_x64", True)
from lagrangebench.case_setup import case_builder
from lagrangebench.data import H5Dataset
from lagrangebench.defaults import defaults

src = sys.argv[1]
ds = H5Dataset("train", src, input_seq_length=6, extra_seq_length=3)  # default backend
meta = ds.metadata
bounds = np.array(meta["bounds"])
case = case_builder(box=bounds[:, 1] - bounds[:, 0], metadata=meta, input_seq_length=6,
                    external_force_fn=ds.external_force_fn)
r = meta["default_connectivity_radius"]
print("force_fn(0) =", ds.external_force_fn(np.zeros(meta["dim"])))
for i in range(len(ds.traj_keys)):
    pos, pt = ds[i * (len(ds) // len(ds.traj_keys))]
    _, feats, _, nbrs = case.allocate(jax.random.PRNGKey(0), (pos, pt))
    rec, snd = np.asarray(nbrs.idx)
    N = len(pt)
    ok = rec < N
    rec, snd = rec[ok], snd[ok]
    pad = pt == -1
    pad_edges = int(pad[rec].sum() + pad[snd].sum())
    x = np.asarray(pos[:, 5])  # the position LagrangeBench builds the graph on
    real = np.flatnonzero(~pad)
    d = np.linalg.norm(x[real, None] - x[None, real], axis=-1)
    want = {(int(real[a]), int(real[b])) for a, b in zip(*np.nonzero(d < r))}
    got = {(int(a), int(b)) for a, b in zip(snd, rec) if not pad[a] and not pad[b]}
    print(f"sample {i}: N={N} pads={int(pad.sum())} types={sorted(set(pt.tolist()))} "
          f"edges={len(got)} pad_edges={pad_edges} brute_force_real_edges={len(want)} "
          f"bound_feature_range=[{float(feats['bound'].min()):.2f}, "
          f"{float(feats['bound'].max()):.2f}]")
    assert pad_edges == 0, "pad rows are linked"
    assert got == want, f"real edges differ from brute force: {len(got ^ want)}"
print("neighbour list OK")
EOF
) || fail "LagrangeBench neighbour-list check"

step "train GNS for $STEPS steps (LagrangeBench defaults) and its rollout evaluation"
cat > "$WORK/gns.yaml" <<EOF
extends: LAGRANGEBENCH_DEFAULTS

dataset:
  src: $WORK/quickstart_lb

model:
  name: gns
  num_mp_steps: 2
  latent_dim: 16

train:
  step_max: $STEPS
  num_workers: 0

logging:
  log_steps: 5
  eval_steps: 10
  ckp_dir: $WORK/ckp

eval:
  train:
    n_trajs: 1
  infer:
    n_trajs: 2
    batch_size: 1
    out_type: pkl
EOF
(cd "$WORK" && JAX_PLATFORMS=cpu CUDA_VISIBLE_DEVICES=-1 "$PY" - "$WORK/gns.yaml" <<'EOF'
import sys
from omegaconf import OmegaConf
from lagrangebench.defaults import defaults

cfg = OmegaConf.load(sys.argv[1])
assert cfg.pop("extends") == "LAGRANGEBENCH_DEFAULTS"
cfg = OmegaConf.merge(defaults, cfg, OmegaConf.create({"gpu": -1}))
print("neighbors:", OmegaConf.to_container(cfg.neighbors), "dtype:", cfg.dtype)
from lagrangebench.runner import train_or_infer  # what main.py calls
rc = train_or_infer(cfg)
assert rc == 0, rc
EOF
) 2>&1 | tee "$WORK/train.log" | grep -v "^\s*$" | grep -iv "warn" | tail -40
[ "${PIPESTATUS[0]}" -eq 0 ] || fail "LagrangeBench training / inference"
grep -q "Metrics of .* on valid split" "$WORK/train.log" || fail "no rollout metrics printed"
CKP=$(ls -d "$WORK"/ckp/*/best | head -1)
[ -f "$CKP/params_tree.pkl" ] || fail "no checkpoint in $WORK/ckp"

step "rollout evaluation on the test split (mode=infer, eval.test=True)"
(cd "$WORK" && JAX_PLATFORMS=cpu "$PY" - "$CKP" <<'EOF'
import os
import sys
from omegaconf import OmegaConf
from lagrangebench.defaults import defaults

ckp = sys.argv[1]
cfg = OmegaConf.merge(defaults, OmegaConf.load(os.path.join(ckp, "config.yaml")))
cfg.mode, cfg.load_ckp, cfg.eval.test = "infer", ckp, True
cfg.eval.rollout_dir = os.path.join(os.path.dirname(ckp), "rollout_test")
from lagrangebench.runner import train_or_infer
assert train_or_infer(cfg) == 0
EOF
) 2>&1 | tee "$WORK/infer.log" | grep -iv "warn" | tail -8
[ "${PIPESTATUS[0]}" -eq 0 ] || fail "LagrangeBench test-split rollout"
grep -q "on test split" "$WORK/infer.log" || fail "no test-split metrics printed"
ls "$WORK"/ckp/*/rollout_test/*.pkl >/dev/null 2>&1 || fail "no rollout files written"

echo
echo "check-lagrangebench: PASS (lagrangebench $LB_VERSION, GNS trained $STEPS steps on a"\
     "torchmix multiphase export, rollouts evaluated on valid and test)"
