"""The ``flowmotion`` console script: signals handled before anything heavy is imported.

A SIGINT or SIGTERM that arrives while the command starts (Python importing typer, numpy,
OpenCV; options parsed; inputs checked) ends it at once with one line and its exit code
(130, 143): nothing has been written then. The handlers are installed by the first line of
flowmotion's code; a signal in the interpreter's own start-up before it (20-50 ms) meets Python's
defaults (SIGINT: a KeyboardInterrupt; SIGTERM: killed by the signal, exit status -15). A run replaces these handlers with its own
(flowmotion.interrupts.stop_on_signals: stop between pairs, files closed) and puts them
back when it ends. A signal ignored when the command starts (SIG_IGN from its parent: a background
job, ``nohup``) stays ignored throughout. FFmpeg's own messages (``moov atom not found``) and the Rerun SDK's
(``ERROR re_log_encoding::rrd::file_sink: Failed to write ...``) are silenced unless
``--verbose`` (or ``RUST_LOG`` is set): flowmotion says what went wrong in its own words.
"""

import os
import signal
import sys


def _early(signum, frame):
    name, code = ("terminated", 143) if signum == signal.SIGTERM else ("interrupted", 130)
    try:
        os.write(2, f"flowmotion: {name}\n".encode())
    finally:
        os._exit(code)


def entry() -> None:
    # BLAS runs single-threaded during a run anyway (threadpoolctl, flowmotion.parallel); with
    # its default of a thread per core, OpenBLAS reserves a buffer per thread when it loads and,
    # under an address-space limit (ulimit -v), spins forever in that allocation (found by
    # review: `run --jobs 2` hung at 100 % CPU inside scipy's BLAS import).
    for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(name, "1")
    verbose = any(a == "--verbose" or (a.startswith("-v") and set(a[1:]) == {"v"}) for a in sys.argv[1:])
    if not verbose:
        os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
        # Rerun's own log lines (read when rerun is imported): on a full disk its file writer
        # printed three timestamped ERROR/WARN lines; flowmotion says it in one (OutputError).
        os.environ.setdefault("RUST_LOG", "off")
    # A signal the parent ignored stays ignored (a background job of a non-interactive shell, nohup
    # and the like start their children with SIGINT ignored: a Ctrl-C meant for the foreground).
    for sig in (signal.SIGINT, signal.SIGTERM):
        if signal.getsignal(sig) is not signal.SIG_IGN:
            signal.signal(sig, _early)
    # `flowmotion eval RUN | head -1`: a closed output pipe ends the reporting commands as it ends
    # cat or grep (SIGPIPE, exit status 141 in the shell, no message), not with click's silent
    # exit 1 (which is "a bug" here); they have written their files when they print. The commands
    # that write as they go (run, batch, synth, calibrate) keep Python's handling: batch talks to
    # Dask over sockets, where a broken connection must be an error, not a death.
    command = next((a for a in sys.argv[1:] if not a.startswith("-")), "")
    if command in ("eval", "info", "camera", "version") and hasattr(signal, "SIGPIPE"):
        signal.signal(signal.SIGPIPE, signal.SIG_DFL)
    from flowmotion_cli.versions import answer

    text = answer(sys.argv[1:])  # the version alone: no command line to build
    if text is not None:
        print(text)
        return
    import flowmotion_cli.main as main
    from flowmotion_cli.main import app, path_refused

    main.OWN_PROCESS = True
    try:
        app()
    except OSError as exc:  # a path the OS refused where no command's own handler saw it
        refused = path_refused(exc)
        if refused is None:
            raise
        if verbose:
            import traceback

            traceback.print_exc()
        os.write(2, f"flowmotion: {refused[1]}\n".encode(errors="replace"))
        sys.exit(refused[0])
