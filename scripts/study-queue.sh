#!/usr/bin/env bash
# The background runs behind docs/results/bipedalwalker-v3 (issues 27, 28 and 30): two
# lanes, one per core, each a list of `td3lab compare` commands run one after the other.
# Every command skips its finished runs and resumes the others from their checkpoints, so
# `start` after any stop (a pause, the end of a session, a new machine with the run folders
# lost) carries on where the folders are. Each run trains with one thread, so the two lanes
# do not slow each other.
#
#   scripts/study-queue.sh start    # both lanes in the background; logs in $STUDY/logs
#   scripts/study-queue.sh pause    # stop both at a checkpoint (start resumes exactly)
#   scripts/study-queue.sh status   # what is running, each run folder's steps
#   scripts/study-queue.sh check    # every command with --dry-run: refused input shows here
#
# STUDY (default /root/study) holds the run folders, outside the work tree. TD3LAB is the
# command (default: td3lab on PATH, else .venv/bin/td3lab beside this script; words are
# split, so "python -m td3lab" works).
set -u
STUDY=${STUDY:-/root/study}
HERE=$(cd "$(dirname "$0")/.." && pwd)
TD3LAB=${TD3LAB:-$(command -v td3lab || echo "$HERE/.venv/bin/td3lab")}
ENV_ID=BipedalWalker-v3

# One run (or a preset's seeds) into a folder: compare's exit 0 or 1 (a run failed or
# diverged: the report says so) goes on to the next item; a stop ends the lane. An item
# whose runs were since extended past its steps (a 300,000-step run of the study, now on
# its way to 1,000,000) is done: compare would refuse the shorter total.
item() {
	local out=$1 algos=$2 seeds=$3 steps=$4
	shift 4
	local algo seed
	for algo in ${algos//,/ }; do
		for seed in ${seeds//,/ }; do
			extended "$STUDY/$out/${algo}__seed$seed/config.json" "$steps" && return 0
		done
	done
	if [ -n "${DRY_RUN:-}" ]; then
		set -- "$@" --dry-run
	elif [ -e "$STUDY/PAUSED" ]; then
		exit 0
	fi
	$TD3LAB compare --algos "$algos" --seeds "$seeds" --env "$ENV_ID" \
		--total-steps "$steps" --out "$STUDY/$out" --workers 1 --threads 1 \
		--population off "$@"
	local rc=$?
	[ -z "${DRY_RUN:-}" ] && [ -e "$STUDY/PAUSED" ] && exit 0
	[ "$rc" -le 1 ] || exit "$rc"
}

extended() {
	[ -e "$1" ] && python3 -c 'import json, sys
sys.exit(json.load(open(sys.argv[1]))["total_steps"] <= int(sys.argv[2]))' "$1" "$2"
}

# Core A: issue 30 (td7 seeds 1-2, then one ablation per part that looks decisive), then the
# Zoo-settings td3 of docs/results/bipedalwalker-v3-zoo-settings.
lane_a() {
	item td7 td7 1 300000 --set precision=fp32
	item td7 td7 2 300000 --set precision=fp32
	item td7-no-checkpoints td7 0 300000 --set precision=fp32 --set policy_checkpoints=false
	item td7-no-sale td7 0 300000 --set precision=fp32 --set sale=false
	item zoo-settings td3 0 300000 --set precision=fp32 --set exploration_noise=0.1 \
		--set exploration_noise_final=0.1 --set gamma=0.98 --set buffer_size=200000
}

# Core B: issue 27 (bf16 td3-3c seed 0; target_critics=2 and the study's td3 interleaved;
# td3 seeds 3-4), then issue 28 (the study to 1,000,000 steps: the 300,000-step runs in
# bipedalwalker-v3/ are extended exactly, the disputed pair first).
lane_b() {
	item td3-3c-bf16 td3-3c 0 300000 --set precision=bf16
	for seed in 0 1 2; do
		item bipedalwalker-v3 td3 "$seed" 300000 --set precision=fp32
		item td3-3c-m2 td3-3c "$seed" 300000 --set precision=fp32 --set target_critics=2
	done
	item pair-seeds34 td3 3,4 300000 --set precision=fp32
	for algo in td3-3c td3 td3-new-layers td3-1c ddpg; do
		item bipedalwalker-v3 "$algo" 0,1,2 1000000 --set precision=fp32
	done
}

case ${1:-} in
start)
	mkdir -p "$STUDY/logs"
	if [ -e "$STUDY/lanes.pid" ] && kill -0 $(cat "$STUDY/lanes.pid") 2>/dev/null; then
		echo "$0: the queue is running already (pids $(cat "$STUDY/lanes.pid"))" >&2
		exit 2
	fi
	rm -f "$STUDY/PAUSED"
	stamp=$(date -u +%Y%m%dT%H%M%S)
	(lane_a) >"$STUDY/logs/a-$stamp.log" 2>&1 </dev/null &
	a=$!
	(lane_b) >"$STUDY/logs/b-$stamp.log" 2>&1 </dev/null &
	echo "$a $!" >"$STUDY/lanes.pid"
	echo "started: logs in $STUDY/logs/{a,b}-$stamp.log"
	;;
pause)
	[ -e "$STUDY/lanes.pid" ] || { echo "$0: no queue was started in $STUDY" >&2; exit 2; }
	touch "$STUDY/PAUSED"
	# the lanes' own compare commands: compare passes the stop on to its trainings
	for lane in $(cat "$STUDY/lanes.pid"); do pkill -TERM -P "$lane" || true; done
	while kill -0 $(cat "$STUDY/lanes.pid") 2>/dev/null; do sleep 2; done
	echo "paused: every run at a checkpoint"
	;;
check)
	(DRY_RUN=1 lane_a) && (DRY_RUN=1 lane_b)
	;;
status)
	pgrep -af "td3lab train" | sed 's/.*--out //' || echo "nothing running"
	for run in "$STUDY"/*/*__seed*/; do
		[ -e "$run/run.json" ] || continue
		python3 -c 'import json,sys; r=json.load(open(sys.argv[1])); print(sys.argv[2], r.get("status"), r.get("steps_done"), "of", r.get("total_steps"))' "$run/run.json" "${run#"$STUDY"/}"
	done
	;;
*)
	echo "usage: $0 start|pause|status" >&2
	exit 2
	;;
esac
