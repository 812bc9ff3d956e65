"""The exit statuses every command shares (0: done, 1: a check or case failed)."""

EXIT_ERROR = 2  # a library error, printed as one line
EXIT_INTERRUPTED = 130  # Ctrl-C, SIGTERM or SIGHUP; what was recorded is kept
