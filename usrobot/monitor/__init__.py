"""Live and offline monitor: the probe's image with the detected sections, the servo's plots, the campaign.

``--monitor [HOST:]PORT`` on ``usrobot servo`` / ``run`` / ``resume`` (``usrobot.monitor.cli``), and
``usrobot inspect`` for recordings (``usrobot.monitor.inspect``). See docs/monitor.md.
"""
