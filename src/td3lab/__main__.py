import signal

# Ctrl-C while td3lab's own imports run ends the process quietly (`cli.import_quietly`);
# a SIGINT ignored (`td3lab ... &` from a script) stays ignored.
default = signal.getsignal(signal.SIGINT)
quiet = default is not signal.SIG_IGN and default is not None  # None: not set from Python
if quiet:
    signal.signal(signal.SIGINT, signal.SIG_DFL)

from td3lab.cli import main  # noqa: E402

if quiet:
    signal.signal(signal.SIGINT, default)
raise SystemExit(main())
