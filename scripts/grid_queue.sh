#!/usr/bin/env bash
# A queue of grid cells in a text file, shared safely by the lanes of scripts/run_grid.sh: one cell a line
# (env:method:seed:frames[:extra]), blank lines and lines starting with # ignored.
#
#   bash scripts/grid_queue.sh pop FILE    # prints the first cell and removes it from FILE; prints nothing when none is left
#   bash scripts/grid_queue.sh claim ROOT LANE CELL   # writes CELL to ROOT/running_LANE; exit 1 if another lane runs it
#
# A pop holds FILE.lock (flock), so lanes that share one FILE never take the same cell. Edit FILE at any time to
# add, drop or reorder the cells not yet taken (an editor's save replaces the file; a pop never sees half of one).
# A claim holds ROOT/running.lock: a cell that a queue names twice (or that a list and a queue share) is run by one
# lane only, not by two at once into one run folder, whose checkpoints would collide.
set -euo pipefail
usage="usage: bash scripts/grid_queue.sh pop FILE, or bash scripts/grid_queue.sh claim ROOT LANE CELL"
if [ "${1:-}" = claim ]; then
    if [ $# -ne 4 ] || [ -z "$4" ]; then echo "$usage" >&2; exit 2; fi
    root=$2 lane=$3 cell=$4
    if [ ! -d "$root" ]; then echo "grid root $root does not exist: run_grid.sh makes it" >&2; exit 2; fi
    {
        flock 9
        for running in "$root"/running_*; do
            [ -f "$running" ] && [ "$running" != "$root/running_$lane" ] || continue
            if [ "$(cat "$running")" = "$cell" ]; then
                echo "$(date +%H:%M:%S) skip $cell: lane ${running##*/running_} runs it" >&2; exit 1
            fi
        done
        printf '%s\n' "$cell" > "$root/running_$lane"
    } 9> "$root/running.lock"
    exit 0
fi
if [ $# -ne 2 ] || [ "$1" != pop ]; then
    echo "$usage" >&2; exit 2
fi
file=$2
if [ ! -f "$file" ]; then
    echo "grid queue $file does not exist: write one cell a line into it (env:method:seed:frames[:extra])" >&2; exit 2
fi
{
    flock 9
    cell=$(awk 'NF && $1 !~ /^#/ {print $1; exit}' "$file")
    if [ -n "$cell" ]; then
        # drop that line (its first occurrence only), into a new file moved over the old one
        awk -v c="$cell" '!done && NF && $1 == c {done = 1; next} {print}' "$file" > "$file.tmp.$$"
        mv "$file.tmp.$$" "$file"
    fi
} 9> "$file.lock"
if [ -n "$cell" ]; then printf '%s\n' "$cell"; fi
