"""Exit codes of every pumhil command (README, "Exit codes"). One place; the others import."""

from __future__ import annotations

__all__ = ["EXIT_OK", "EXIT_FAILED", "EXIT_BAD_INPUT", "EXIT_SAFETY_STOP", "EXIT_BUS_FAILURE",
           "EXIT_HOST_FAILURE", "EXIT_OPERATOR_STOP"]

EXIT_OK = 0
#: ``pumhil accept``: a step's check failed.
EXIT_FAILED = 1
#: A bad input (file, key, value, flag): nothing was sent, nothing moved.
EXIT_BAD_INPUT = 2
#: The safety supervisor stopped the run (limits, drive fault, EMCY, a second master).
EXIT_SAFETY_STOP = 3
#: The bus or a node failed (lost, silent, refused frames, enable timeout).
EXIT_BUS_FAILURE = 4
#: pumhil's own side failed: the run folder could not be written (a full disk), stdout was
#: closed, or the parent process failed or went silent. The loop stopped the drives.
EXIT_HOST_FAILURE = 5
#: The operator stopped the run (q, Ctrl-C, SIGTERM, SIGHUP, SIGQUIT).
EXIT_OPERATOR_STOP = 130
