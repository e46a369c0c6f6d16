#!/bin/bash
# The GPU check (issue 14), one call on a lent device machine, figures into $OUT:
#   ragno bench model on CUDA at the paper scale, float32 and bf16 autocast, for Cam_few, Cam3D_few,
#   3D_all and PP_all (full frames / s, training samples / s, peak memory, FLOP/s against the GPU's
#   own measured matmul / conv FLOP/s); then a short `ragno train` and `ragno eval` on CUDA (synthetic).
# Writes $OUT/gpu_check.md (the tables for the README), $OUT/gpu_check.log and bench_*.json.
#
# Installs nothing the machine has: hydra-core, omegaconf, antlr4 and tensorboardX travel as wheels in
# .whl (ignored by git; fill it with `scripts/gpu_check.sh --wheels` here, where pip works).
#   device run:  bash scripts/gpu_check.sh            (carry [".whl"], timeout_s 540: about 6-8 minutes)
#   dry run here: DEVICE=cpu QUICK=1 bash scripts/gpu_check.sh   (the same steps at the CPU scale, small)
set -u -o pipefail
cd "$(dirname "$0")/.."

if [ "${1:-}" = "--wheels" ]; then  # here: download the pure-Python packages the device image lacks
    python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
        --platform manylinux_2_28_x86_64 -d .whl hydra-core==1.3.8 omegaconf==2.3.1 tensorboardX==2.6.5
    python3 -m pip wheel -q --no-deps -w .whl antlr4-python3-runtime==4.9.3  # sdist only on PyPI
    ls .whl
    exit 0
fi

OUT=${OUT:-/tmp/gpu_check}
DEVICE=${DEVICE:-cuda}
export DEVICE
QUICK=${QUICK:-0}
mkdir -p "$OUT"
LOG="$OUT/gpu_check.log"
: > "$LOG"
if ! python3 -c "import hydra, omegaconf, tensorboardX" 2>/dev/null; then
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/ragno_site .whl/*.whl \
        || { echo "missing packages and no wheels in .whl (run scripts/gpu_check.sh --wheels first)" | tee -a "$LOG"; exit 2; }
    export PYTHONPATH=/tmp/ragno_site
fi
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1 RAGNO_CACHE=/tmp/ragno_cache
R="python3 -m ragno.cli"

log() { echo "== $* ($(date +%T))" | tee -a "$LOG"; }
step() { log "$*"; "$@" 2>&1 | tee -a "$LOG" | grep -v "it/s" | tail -n 40; }

log "machine"
{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv 2>/dev/null || echo "no nvidia-smi"
  python3 -c "import torch, lightning; print('torch', torch.__version__, 'cuda', torch.cuda.is_available(), 'lightning', lightning.__version__)"
} 2>&1 | tee -a "$LOG"

if [ "$QUICK" = 1 ]; then
    SCALE="scale=cpu"; PRESETS="cam_few pp_all"; PRECISIONS="32"; FRAMES=8; EPOCHS=1
else
    SCALE="scale=paper"; PRESETS="cam_few cam3d_few 3d_all pp_all"; PRECISIONS="32 bf16"; FRAMES=40; EPOCHS=2
fi
THREADS=$([ "$DEVICE" = cpu ] && echo 1 || echo null)
for m in $PRESETS; do
    for p in $PRECISIONS; do
        step $R bench model model=$m $SCALE bench.device=$DEVICE bench.precision=$p bench.threads=$THREADS \
            bench.layers=false bench.repeats=5 "bench.json=$OUT/bench_${m}_${p}.json"
    done
done

# channels_last=auto leaves CUDA in PyTorch's default layout: Cam_few in channels-last too, to decide it.
for p in $PRECISIONS; do
    step $R bench model model=cam_few $SCALE bench.device=$DEVICE bench.precision=$p bench.threads=$THREADS \
        bench.layers=false bench.repeats=5 bench.channels_last=true bench.flops=false "bench.json=$OUT/bench_cam_few_${p}_cl.json"
done

ACCEL=$([ "$DEVICE" = cpu ] && echo cpu || echo gpu)
RUN=/tmp/ragno_gpu_train
rm -rf "$RUN"
step $R train model=cam_few data.frames=$FRAMES data.val_fraction=0.25 trainer.max_epochs=$EPOCHS \
    trainer.accelerator=$ACCEL trainer.devices=1 data.loader.num_workers=4 trainer.enable_progress_bar=false \
    "hydra.run.dir=$RUN"
step $R eval "ckpt=$RUN/checkpoints/last.ckpt" data.frames=$FRAMES data.val_fraction=0.25 eval.device=$DEVICE \
    "eval.layers=[64,16]" "hydra.run.dir=$RUN/eval"
cp "$RUN/metrics.json" "$OUT/train_metrics.json" 2>/dev/null
cp "$RUN/eval/eval.json" "$OUT/eval.json" 2>/dev/null

log "summary"
python3 - "$OUT" <<'EOF' 2>&1 | tee -a "$LOG"
import glob, json, os, sys
out, dev = sys.argv[1], os.environ.get("DEVICE", "cuda")
rows = []
for f in sorted(glob.glob(os.path.join(out, "bench_*.json"))):
    d = json.load(open(f))
    for r in d.get("presets", [d]):
        fl = r.get("flops", {})
        frac = lambda k: f"{100 * fl[k]['fraction_of_conv_limit']:.0f} %" if k in fl else "-"
        mem = lambda k: f"{r[k]:,.0f}" if r.get(k) is not None else "-"
        layout = " (channels-last)" if r.get("channels_last") else ""
        rows.append(f"| {r['preset']}{layout} | {r['precision']} | {r['full_frames_per_s']:.1f} | {r['training_samples_per_s']:.1f} "
                    f"| {mem('peak_memory_full_mib')} | {mem('peak_memory_train_mib')} | {frac('forward_full')} | {frac('forward_backward_crop')} |")
lim = None
for f in sorted(glob.glob(os.path.join(out, "bench_*_32.json"))):
    lim = json.load(open(f)).get("limits") or lim
lines = ["| preset | precision | full frames / s | training samples / s | peak MiB, full frame | peak MiB, training step "
         "| forward, of conv limit | training step, of conv limit |", "|" + "---|" * 8, *rows]
if lim:
    lines += ["", f"float32 limits measured in the same runs: matmul {lim['matmul']['flop_per_s'] / 1e12:.3g} TFLOP/s, "
                  f"3x3 conv {lim['conv']['flop_per_s'] / 1e12:.3g} TFLOP/s"]
try:
    m = json.load(open(os.path.join(out, "train_metrics.json")))["metrics"]
    lines += ["", f"ragno train (Cam_few, synthetic, {dev}): global step {m['global_step']:.0f}, val mAP {100 * m.get('val/mAP', float('nan')):.1f} %"]
    ev = json.load(open(os.path.join(out, "eval.json")))
    lines += [f"ragno eval on {dev}: " + ", ".join(f"{r['layers']} layers mAP {100 * r['mAP']:.1f} %" for r in ev["rows"])]
except (OSError, KeyError, ValueError) as e:
    lines += ["", f"train / eval figures missing: {e}"]
text = "\n".join(lines) + "\n"
open(os.path.join(out, "gpu_check.md"), "w").write(text)
print(text)
EOF
