"""diffdesign_ros: diffusion generative inverse design of fluid-shaping tools on ROS 2.

Implements Vlastelica et al. 2023, "Diffusion Generative Inverse Design". The core packages
(``physics``, ``learned``, ``optim``, ``diffusion``, ``bags``) import no ROS; ``nodes`` holds
the thin rclpy adapters.
"""

__version__ = '0.1.0'
