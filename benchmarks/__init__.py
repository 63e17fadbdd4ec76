"""Benchmarks of photostereo: speed against accuracy, stability, scaling, real data.

Run them all with ``python -m benchmarks.run [--quick]`` (``make bench`` /
``make bench-quick``). Each section writes JSON under ``benchmarks/results``;
charts and ``BENCHMARKS.md`` are generated from that JSON by
:mod:`benchmarks.report`, never typed by hand.
"""
