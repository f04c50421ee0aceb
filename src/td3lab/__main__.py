import sys

try:
    from td3lab.cli import main
except KeyboardInterrupt:  # Ctrl-C while importing torch: nothing started yet
    print("td3lab: interrupted", file=sys.stderr)
    sys.exit(130)

raise SystemExit(main())
