"""The real-time path: what runs in the loop process once per period.

It imports only ``pumhil.protocol``, ``pumhil.controllers``, ``pumhil.motion`` and
``pumhil.config`` (an import-linter contract in CI); never the simulator, the files or the
terminal.
"""
