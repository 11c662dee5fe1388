"""Training: the joint optimisation and what it leaves behind.

``config`` (``GenerateConfig``, grouped by concern, saved flat), ``defaults`` (what a user
starts from per style), ``trainer`` (the loop: ``generate``), ``initial`` (the paths it
starts from), ``stroke_lines`` (the lines strokes should draw, seen from 16 views), ``checkpoint``, ``artifact`` (result files), ``metrics``
(legibility, visibility and icon measures) and ``report`` (the test-view report the demo,
the benchmarks and the batch write).

May import: every other part of ``core``; nothing in ``core`` imports it.
"""
