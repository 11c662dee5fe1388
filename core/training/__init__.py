"""Training: the joint optimisation and what it leaves behind.

``trainer`` (the loop: ``GenerateConfig``, ``generate``), ``artifact`` (result files),
``metrics`` (legibility, visibility and icon measures).

May import: every other part of ``core``; nothing in ``core`` imports it.
"""
