"""Training of the SAM-6D Pose Estimation Model: loss, pose noise, schedule, data, trainer.

Import the submodules directly (`sam6d.training.loss`, `.noise`, `.schedule`, `.data`,
`.trainer`); nothing heavy is imported here.
"""
