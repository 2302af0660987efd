#!/usr/bin/env bash
# A queue of grid cells in a text file, shared safely by the lanes of scripts/run_grid.sh: one cell a line
# (env:method:seed:frames[:extra]), blank lines and lines starting with # ignored.
#
#   bash scripts/grid_queue.sh pop FILE    # prints the first cell and removes it from FILE; prints nothing when none is left
#
# A pop holds FILE.lock (flock), so lanes that share one FILE never take the same cell. Edit FILE at any time to
# add, drop or reorder the cells not yet taken (an editor's save replaces the file; a pop never sees half of one).
set -euo pipefail
if [ $# -ne 2 ] || [ "$1" != pop ]; then
    echo "usage: bash scripts/grid_queue.sh pop FILE" >&2; exit 2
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
