"""diffdesign_ros: diffusion generative inverse design of fluid-shaping tools on ROS 2.

Implements Vlastelica et al. 2023, "Diffusion Generative Inverse Design". The core packages
(``physics``, ``learned``, ``optim``, ``diffusion``, ``bags``) import no ROS; ``nodes`` holds
the thin rclpy adapters.

OpenMP threads (torch's CPU kernels) sleep instead of spinning while they wait, unless the
environment says otherwise: a node graph runs several torch processes on one host, and
spinning threads starve each other. Measured: the learned model's gradient of 2 Contain
designs, 2 torch threads on 2 cores shared with other work (load average 2-5), took 13.8, 89.3
and 184.5 s spinning (``OMP_WAIT_POLICY=ACTIVE``) and 16.1, 20.1 and 22.8 s sleeping
(``PASSIVE``). The variable must be set before torch is imported.
"""

import os

os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')

__version__ = '0.1.0'
