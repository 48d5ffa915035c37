"""Operator tools: ``pumhil run`` and its processes (the simulator, the recorder, the trace),
``check``, ``accept``, the dashboard and the reports. Only the CLI imports them."""
