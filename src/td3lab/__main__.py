import signal

# Ctrl-C while the imports run ends the process quietly (`cli.quiet_ctrl_c`).
signal.signal(signal.SIGINT, signal.SIG_DFL)

from td3lab.cli import main  # noqa: E402

raise SystemExit(main())
