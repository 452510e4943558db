"""usrobot: automatic spatial calibration of a robotized 3D ultrasound probe by visual servoing."""

__version__ = "0.1.0"
