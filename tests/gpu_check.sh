#!/usr/bin/env bash
# The GPU figures of tests/README.md's Speed section (issue 13), in named parts (not collected by pytest):
#
#   bash tests/gpu_check.sh OUT_DIR [PART ...]           # on the GPU machine, from the repository root
#   bash tests/gpu_check.sh OUT_DIR --smoke [PART ...]   # the same parts at toy sizes on the CPU
#
# Parts (worst case, each part's own time limit); the default is `paper` alone, under 8 minutes in all:
#   paper          cql.py at the kitchen paper config (10 critics 3x512, batch 512): the update's rate eager,
#                  compiled and as a CUDA graph (--compile-mode reduce-overhead), and the hours each projects
#                  for a paper-scale online phase (400K steps, evaluations included) (420 s)
#   acting         anchor.py's online step at the kitchen preset: act after or before the update (45 s)
#   pointmaze-run  anchor.py on PointMaze U-maze: 2K offline updates, 20K online steps, timed (30 + 180 s)
#   cql-updates    cql.py's update at the kitchen and antmaze paper configs: eager, compiled, CUDA graph (240 s)
#   anchor-updates anchor.py's update, the same configs and modes (240 s)
#   graph-run      anchor.py on PointMaze with --compile --compile-mode reduce-overhead --act-before-update:
#                  the CUDA-graph path end to end, 1K offline updates + 5K online steps (200 s)
# Each part appends to OUT_DIR/gpu_check.txt as it finishes, so a call cut short keeps what it measured.
# The GPU machine lacks gymnasium, gymnasium-robotics, mujoco, minari and tyro: `bash tests/gpu_wheels.sh`
# here saves them to .whl/ (48 MB), and the device call carries .whl, e.g. (8 minutes at the worst)
#   python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .whl/*.whl &&
#   PYTHONPATH=/tmp/site bash tests/gpu_check.sh $OUT
# then, device time allowing, `acting pointmaze-run cql-updates` (9 minutes at the worst) and `anchor-updates
# graph-run` (8). All the parts add up to more than a session's 15 device minutes; a part stops at its limit.
# Checked here: the wheel set and --smoke in a Python 3.12 venv holding only the image's packages.
set -u
out=${1:?usage: bash tests/gpu_check.sh OUT_DIR [--smoke] [PART ...]}
shift
smoke=
if [ "${1:-}" = "--smoke" ]; then smoke=1; shift; fi
parts=${*:-paper}
mkdir -p "$out"
log="$out/gpu_check.txt"
py=${PYTHON:-python3}
work=$(mktemp -d)  # datasets and run directories: only the log and the run's evals.csv go to OUT_DIR
trap 'rm -rf "$work"' EXIT
export MINARI_DATASETS_PATH="$work/minari" PYTHONUNBUFFERED=1

if [ -n "$smoke" ]; then
  device=cpu seconds=1 steps=20 online=300 offline=100 modes=eager configs=pointmaze kitchen=pointmaze acting=pointmaze-umaze
  kitchen_domain=pointmaze
  graph_flags=  # compiling takes minutes on a CPU, and captures no graph there
  small="--batch-size 32"  # so that the short online phases fill a batch (the runs refuse flags that never update)
  dataset_size="--num-transitions 5000"  # the toy runs read a few thousand transitions: a 100K build is 30 s here
else
  device=cuda seconds=4 steps=300 online=20000 offline=2000 modes=eager,default,reduce-overhead configs=kitchen,antmaze
  kitchen=kitchen acting=kitchen-mixed graph_flags="--compile --compile-mode reduce-overhead" small= dataset_size=
  kitchen_domain=kitchen
fi

run_part() {  # run_part LIMIT_SECONDS TITLE COMMAND...
  local limit=$1 title=$2
  shift 2
  [ -n "$smoke" ] && limit=0  # the cuts keep a GPU session inside its minutes; at toy sizes on a CPU (the test) none
  { echo "## $title"; echo "\$ $*"; } >>"$log"
  local t0=$SECONDS
  timeout "$limit" "$@" >>"$log" 2>"$work/stderr"
  local rc=$?
  [ $rc -ne 0 ] && { echo "(exit $rc$([ $rc -eq 124 ] && echo ": cut at ${limit} s"); stderr tail:)"; tail -5 "$work/stderr"; } >>"$log"
  { echo "($((SECONDS - t0)) s)"; echo; } >>"$log"
}

{
  echo "# tests/gpu_check.sh $(date -u +%Y-%m-%dT%H:%MZ), commit $(git rev-parse --short HEAD 2>/dev/null), parts: $parts"
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null || echo "no nvidia-smi"
  $py -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda, 'threads', torch.get_num_threads())"
  echo
} >>"$log"

bench="$py tests/benchmark_update.py --device $device --seconds $seconds"
for part in $parts; do
  case $part in
    paper) run_part 420 "cql.py at the kitchen paper config: update rate and projected hours per mode" \
             $bench --algo cql --project --only $kitchen_domain --modes $modes ;;
    acting) run_part 45 "anchor.py online step order: does acting wait for the update?" \
              $bench --algo anchor --acting $acting --steps $steps ;;
    pointmaze-run)
      run_part 30 "PointMaze U-maze dataset" $py algos/make_dataset.py pointmaze-umaze $dataset_size
      run_part 180 "anchor.py, PointMaze U-maze, $offline offline updates + $online online steps (eager)" \
        $py algos/anchor.py --env pointmaze-umaze --device $device --offline-steps $offline --online-steps $online \
        --warmup-steps $((online / 10)) $small --log-every 2000 --run-dir "$work/anchor-pointmaze"
      cp "$work/anchor-pointmaze/evals.csv" "$out/anchor_pointmaze_evals.csv" 2>/dev/null ;;
    cql-updates) run_part 240 "cql.py update step" $bench --algo cql --only $configs --modes $modes ;;
    anchor-updates) run_part 240 "anchor.py update step" $bench --algo anchor --only $configs --modes $modes ;;
    graph-run)
      [ -d "$MINARI_DATASETS_PATH/generated/pointmaze-umaze-v0" ] ||
        run_part 30 "PointMaze U-maze dataset" $py algos/make_dataset.py pointmaze-umaze $dataset_size
      # shellcheck disable=SC2086
      run_part 200 "anchor.py, PointMaze U-maze, $graph_flags --act-before-update" $py algos/anchor.py \
        --env pointmaze-umaze --device $device --offline-steps $((offline / 2)) --online-steps $((online / 4)) \
        --warmup-steps $((online / 20)) $small --log-every 1000 $graph_flags --act-before-update --run-dir "$work/anchor-graph" ;;
    *) echo "unknown part '$part': choose from paper acting pointmaze-run cql-updates anchor-updates graph-run" | tee -a "$log"
       exit 2 ;;
  esac
done
cat "$log"
