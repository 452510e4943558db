"""Test doubles of vendor libraries and devices that behave like the real ones (timing, refusals, watchdogs),
for the driver tests: ``ur_rtde`` (ur-rtde 1.6.5 and a UR controller) and ``capture`` (OpenCV's V4L2 capture
and a frame grabber on the kernel's buffer queue)."""
