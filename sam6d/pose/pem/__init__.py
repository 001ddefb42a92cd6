"""PEM (Pose Estimation Model) of SAM-6D: the official network and its inference math in pure PyTorch."""
