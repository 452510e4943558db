"""The project's benchmarks: developer tools of the checkout, not installed with usrobot.

``usrobot bench`` (from a checkout), ``python -m benchmarks.bench`` or ``python tools/bench.py`` run ``bench.main``.
"""
