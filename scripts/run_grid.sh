#!/usr/bin/env bash
# Runs exploration-grid cells in two lanes side by side (OMP_NUM_THREADS=1 each: 1.4x the
# throughput of one process on 2 cores), from a frozen copy of the code (a git worktree of
# HEAD), so that editing the checkout does not change a grid half-way. Every cell is resumable
# (benchmarks/exploration.py resumes from the run's checkpoint) and is exported to
# results/exploration/runs when it finishes; cells found there are skipped.
#
#   bash scripts/run_grid.sh "multiroom:ppo:3:1000000:num_envs=16 multiroom:ppo_rnd:3:1000000:num_envs=16" \
#                            "montezuma:adventurer:0:262144 fetch_pick_and_place:random:0:100000"
#
# (MiniGrid's fixed-layout grid runs 16 envs x 128 steps, the other grids the recipe's 8 x 128: a cell
# must carry its grid's settings; `exploration.py aggregate` names any setting the arms do not share.)
# A cell reference:IMPL:ENV_ID:SEED:FRAMES[:extra] runs benchmarks/reference_ppo.py instead: IMPL sb3 (stable-baselines3's
# PPO, in .venv-sb3: bash benchmarks/reference_ppo_venv.sh) or ours (the recipe's plain PPO, extra its overrides), e.g.
# reference:sb3:FetchReach-v4:0:1000000; its runs go under runs/grid/reference_ppo, exported to
# results/reference_ppo/runs (RUN_GRID_REFERENCE_EXPORT), where `reference_ppo.py compare --root .../ENV_ID` reads them.
# A cell is env:method:seed:frames[:extra recipe args separated by commas], e.g.
# multiroom:adventurer:0:1000000:layout_seed=none for the procedural layout (its runs go
# under multiroom_procedural, in runs/grid and in the export; with minigrid_obs=symbolic too, under
# multiroom_procedural_symbolic; with collector=async, under <env>[...]_async; with compute_dtype=bfloat16,
# under <env>[...]_bf16). Logs: runs/grid/lane_A.log,
# lane_B.log. Stop a lane after its current cell: touch runs/grid/stop_A (or stop_B). The lanes run at nice 19: they take the CPU
# that nothing else wants, so the test suite (and Ray's workers, which Ray starts at nice 15) run at full speed
# beside them. RUN_GRID_ROOT (default runs/grid) and RUN_GRID_EXPORT (default results/exploration/runs) move the
# runs, logs and stop files, and the exported cells. To resume a grid in the tree it started from (after a reboot killed the lanes, say), name that tree:
# RUN_GRID_TREE=/tmp/grid_tree.XXXX bash scripts/run_grid.sh "..." "..." (it is then kept at the end). A lane keeps the
# cell it runs in runs/grid/running_A (or running_B) until the cell ends, and takes that cell first when it starts again,
# so a killed lane loses no cell of its queue. A cell the other lane is running is skipped (a queue that names it twice).
set -euo pipefail
# Linux puts each session's processes in one scheduling group (autogroup) and shares the CPU fairly between the
# groups, whatever their processes' nice values: beside a shell's foreground work, lanes at nice 19 in a group of
# nice 0 took half the CPU. So the lanes run in a session of their own, whose group gets nice 19 as well.
if [ "${RUN_GRID_OWN_SESSION:-}" != 1 ]; then
    RUN_GRID_OWN_SESSION=1 exec setsid -w bash "$0" "$@"
fi
nice_level=${RUN_GRID_NICE:-19}  # 0 for a grid that should not yield (the test of this script)
if [ -w /proc/self/autogroup ]; then echo "$nice_level" > /proc/self/autogroup || true; fi
cd "$(dirname "$0")/.."
repo=$(pwd)
if [ -n "${RUN_GRID_TREE:-}" ]; then
    tree=$RUN_GRID_TREE
    if ! git worktree list --porcelain | grep -qx "worktree $tree"; then
        echo "RUN_GRID_TREE=$tree is not a worktree of $repo (git worktree list names them)" >&2; exit 2
    fi
else
    tree=$(mktemp -d /tmp/grid_tree.XXXX)
    git worktree add -f "$tree" HEAD --detach > /dev/null
fi
ln -sfn "$repo/.venv" "$tree/.venv"
if [ -d "$repo/.venv-sb3" ]; then ln -sfn "$repo/.venv-sb3" "$tree/.venv-sb3"; fi
# where the runs, logs and stop files go, and where finished cells are exported (relative to the checkout)
root=$(realpath -m "${RUN_GRID_ROOT:-runs/grid}")
export_to=$(realpath -m "${RUN_GRID_EXPORT:-results/exploration/runs}")
export_reference=$(realpath -m "${RUN_GRID_REFERENCE_EXPORT:-results/reference_ppo/runs}")
mkdir -p "$root"

reference_cell() {  # a lane's reference:IMPL:ENV_ID:SEED:FRAMES[:extra] cell
    local name=$1 cell=$2 impl env_id seed frames extra python
    local -a args=()
    IFS=: read -r _ impl env_id seed frames extra <<< "$cell"
    if [ -n "${extra:-}" ]; then IFS=, read -r -a args <<< "$extra"; fi
    python=.venv/bin/python
    if [ "$impl" = sb3 ]; then python=.venv-sb3/bin/python; fi
    echo "$(date +%H:%M:%S) start $cell" >> "$root/lane_$name.log"
    if [ ! -x "$tree/$python" ]; then
        echo "$(date +%H:%M:%S) FAILED $cell: no $repo/${python%/bin/python} (bash benchmarks/reference_ppo_venv.sh makes it)" >> "$root/lane_$name.log"
        return
    fi
    (cd "$tree" && OMP_NUM_THREADS=1 PYTHONPATH="$tree" nice -n "$nice_level" "$python" benchmarks/reference_ppo.py "$impl" --env "$env_id" \
        --frames "$frames" --seeds "$seed" --out "$root/reference_ppo" --export "$export_reference" ${args[@]+"${args[@]}"}) \
        >> "$root/lane_$name.log" 2>&1 || echo "$(date +%H:%M:%S) FAILED $cell" >> "$root/lane_$name.log"
    echo "$(date +%H:%M:%S) end $cell" >> "$root/lane_$name.log"
}

lane() {
    local name=$1 cells=$2 cell
    local -a list=()
    if [ "${cells:0:1}" != @ ]; then read -r -a list <<< "$cells"; fi
    while true; do
        [ -f "$root/stop_$name" ] && break
        if [ -s "$root/running_$name" ]; then
            # the cell this lane ran when it was killed (a reboot, a session's end): it resumes from its checkpoint
            cell=$(cat "$root/running_$name")
        elif [ "${cells:0:1}" = @ ]; then
            cell=$(bash scripts/grid_queue.sh pop "${cells:1}" 2>> "$root/lane_$name.log") || break
        else
            cell=${list[0]:-}
            list=("${list[@]:1}")
        fi
        [ -n "$cell" ] || break
        if ! bash scripts/grid_queue.sh claim "$root" "$name" "$cell" 2>> "$root/lane_$name.log"; then
            rm -f "$root/running_$name"  # the other lane runs this cell: this copy is dropped (logged as a skip)
            continue
        fi
        if [ "${cell%%:*}" = reference ]; then
            reference_cell "$name" "$cell"
            rm -f "$root/running_$name"
            continue
        fi
        IFS=: read -r env method seed frames extra <<< "$cell"
        args=() tag=() folder=""
        if [ -n "${extra:-}" ]; then
            IFS=, read -r -a args <<< "$extra"
            case "$extra" in *layout_seed=none*) folder="${env}_procedural" ;; esac
            case "$extra" in *minigrid_obs=symbolic*) folder="${folder:-$env}_symbolic" ;; esac
            case "$extra" in *collector=async*) folder="${folder:-$env}_async" ;; esac
            case "$extra" in *compute_dtype=bfloat16*) folder="${folder:-$env}_bf16" ;; esac
            if [ -n "$folder" ]; then tag=(--tag "$folder"); fi
        fi
        echo "$(date +%H:%M:%S) start $cell" >> "$root/lane_$name.log"
        (cd "$tree" && OMP_NUM_THREADS=1 PYTHONPATH="$tree" nice -n "$nice_level" .venv/bin/python benchmarks/exploration.py run --env "$env" \
            --frames "$frames" --seeds "$seed" --methods "$method" ${tag[@]+"${tag[@]}"} --root "$root" --export "$export_to" \
            eval_every=0 ${args[@]+"${args[@]}"}) >> "$root/lane_$name.log" 2>&1 || echo "$(date +%H:%M:%S) FAILED $cell" >> "$root/lane_$name.log"
        echo "$(date +%H:%M:%S) end $cell" >> "$root/lane_$name.log"
        rm -f "$root/running_$name"
    done
}

lane A "${1:-}" &
lane B "${2:-}" &
wait
if [ -z "${RUN_GRID_TREE:-}" ]; then git worktree remove --force "$tree"; fi
