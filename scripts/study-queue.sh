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
#   scripts/study-queue.sh status   # the trainings running, then what `check` prints
#   scripts/study-queue.sh check    # every command with --dry-run: each run's steps and time
#                                   # left, and any refused input (a renamed key, say)
#
# STUDY (default /root/study) holds the run folders, outside the work tree. TD3LAB is the
# command (default: td3lab on PATH, else .venv/bin/td3lab beside this script; words are
# split, so "python -m td3lab" works).
set -u
STUDY=${STUDY:-/root/study}
HERE=$(cd "$(dirname "$0")/.." && pwd)
TD3LAB=${TD3LAB:-$(command -v td3lab || echo "$HERE/.venv/bin/td3lab")}
ENV_ID=BipedalWalker-v3

# One run (or a preset's seeds) into a folder: compare's exit 0 or 1 (a run failed,
# diverged or was stopped by something else than pause: the next start resumes it) goes on
# to the next item; a refusal (2) or a pause ends the lane. An item
# whose runs were since extended past its steps (a 300,000-step run of the study, now on
# its way to 1,000,000) is done: compare would refuse the shorter total. WORKERS (default
# 1) trainings at a time.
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
	else
		# the other lane may train in this folder, and compare refuses a second compare
		# there: wait for it, holding the folder from here on (compare inherits the lock)
		mkdir -p "$STUDY/$out/logs"
		exec 9>"$STUDY/$out/logs/queue.lock"
		flock 9
		[ -e "$STUDY/PAUSED" ] && exit 0
	fi
	$TD3LAB compare --algos "$algos" --seeds "$seeds" --env "$ENV_ID" \
		--total-steps "$steps" --out "$STUDY/$out" --workers "${WORKERS:-1}" --threads 1 \
		--population off "$@"
	local rc=$?
	[ -n "${DRY_RUN:-}" ] || exec 9>&-
	[ -z "${DRY_RUN:-}" ] && [ -e "$STUDY/PAUSED" ] && exit 0
	[ "$rc" -le 1 ] || exit "$rc"
}

extended() {
	[ -e "$1" ] && python3 -c 'import json, sys
sys.exit(json.load(open(sys.argv[1]))["total_steps"] <= int(sys.argv[2]))' "$1" "$2"
}

# Core A: issue 30 (td7 seeds 1-2, then one ablation per part that looks decisive), then
# the Zoo-settings td3 of docs/results/bipedalwalker-v3-zoo-settings, which no issue waits on.
lane_a() {
	item td7 td7 1 300000 --set precision=fp32
	item td7 td7 2 300000 --set precision=fp32
	item td7-no-checkpoints td7 0 300000 --set precision=fp32 --set policy_checkpoints=false
	item td7-no-sale td7 0 300000 --set precision=fp32 --set sale=false
	item zoo-settings td3 0 300000 --set precision=fp32 --set exploration_noise=0.1 \
		--set exploration_noise_final=0.1 --set gamma=0.98 --set buffer_size=200000
	[ -n "${DRY_RUN:-}" ] || touch "$STUDY/lane-a.done"
}

# Core B: issue 27, all of its runs in one lane so that it closes as soon as they can (bf16
# td3-3c seed 0; the study's td3 and target_critics=2 interleaved; td3 seeds 3-4), then,
# once lane A is done too, issue 28 on both cores: the study to 1,000,000 steps (the
# 300,000-step runs in bipedalwalker-v3/ extended exactly), the disputed pair first.
lane_b() {
	item td3-3c-bf16 td3-3c 0 300000 --set precision=bf16
	for seed in 0 1 2; do
		item bipedalwalker-v3 td3 "$seed" 300000 --set precision=fp32
		item td3-3c-m2 td3-3c "$seed" 300000 --set precision=fp32 --set target_critics=2
	done
	item pair-seeds34 td3 3 300000 --set precision=fp32
	item pair-seeds34 td3 4 300000 --set precision=fp32
	while [ -z "${DRY_RUN:-}" ] && [ ! -e "$STUDY/lane-a.done" ]; do
		[ -e "$STUDY/PAUSED" ] && exit 0
		sleep "${POLL:-30}"
	done
	WORKERS=2 item bipedalwalker-v3 td3-3c,td3 0,1,2 1000000 --set precision=fp32
	WORKERS=2 item bipedalwalker-v3 td3-new-layers,td3-1c,ddpg 0,1,2 1000000 \
		--set precision=fp32
}

# Each lane, and every process it starts, holds $STUDY/lanes.lock shared: the queue runs
# while anyone holds it (a pid file alone can name a process that reused a lane's pid).
running() {
	! flock -n -x "$STUDY/lanes.lock" true
}

lane() {
	exec 8>>"$STUDY/lanes.lock"
	flock -s 8
	"lane_$1"
}

case ${1:-} in
start)
	mkdir -p "$STUDY/logs"
	if running; then
		echo "$0: the queue is running already (lanes $(cat "$STUDY/lanes.pid"))" >&2
		exit 2
	fi
	rm -f "$STUDY/PAUSED" "$STUDY/lane-a.done"
	stamp=$(date -u +%Y%m%dT%H%M%S)
	(lane a) >"$STUDY/logs/a-$stamp.log" 2>&1 </dev/null &
	a=$!
	(lane b) >"$STUDY/logs/b-$stamp.log" 2>&1 </dev/null &
	echo "$a $!" >"$STUDY/lanes.pid"
	echo "started: logs in $STUDY/logs/{a,b}-$stamp.log"
	;;
pause)
	touch "$STUDY/PAUSED"
	# the lanes' own children (compare, or a wait): compare passes the stop on to its
	# trainings and ignores the signal sent again; again until every process is gone
	while running; do
		for lane in $(cat "$STUDY/lanes.pid"); do pkill -TERM -P "$lane" || true; done
		sleep 2
	done
	echo "paused: every run at a checkpoint"
	;;
check | status)
	if [ "$1" = status ]; then
		pgrep -af "td3lab train" | grep -E -- "(--out|--resume) $STUDY/" |
			sed -E 's/.*(--out|--resume) ([^ ]+).*/training: \2/'
	fi
	(DRY_RUN=1 lane_a) && (DRY_RUN=1 lane_b)
	;;
*)
	echo "usage: $0 start|pause|status|check" >&2
	exit 2
	;;
esac
