"""Volume reconstruction from tracked 2-D ultrasound frames (PLUS-compatible) and measures on the volumes."""
