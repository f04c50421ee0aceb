import signal

# Ctrl-C while td3lab's own imports run ends the process quietly (`cli.import_quietly`).
default = signal.signal(signal.SIGINT, signal.SIG_DFL)

from td3lab.cli import main  # noqa: E402

signal.signal(signal.SIGINT, default)
raise SystemExit(main())
