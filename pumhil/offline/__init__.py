"""Offline science: the paper's experiments simulated in-process (compare), the latency sweep,
the latency budget, the paper's tables. The only part of pumhil that may use firmware_sim's
plant directly; nothing here runs in the real-time loop."""
