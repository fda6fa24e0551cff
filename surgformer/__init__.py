"""surgformer: recognition and prediction of surgical gestures and trajectories from robot kinematics."""

__version__ = "0.1.0"
