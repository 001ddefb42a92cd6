"""Object descriptors of image crops: crop preparation, the hand-crafted descriptor, DINOv2."""
