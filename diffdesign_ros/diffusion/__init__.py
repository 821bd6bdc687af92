"""The diffusion prior over designs (the paper's method; no ROS, no simulator).

* :mod:`.sde` - the VP-SDE (Eq. 3-4), noising, the DSM loss (Eq. 5), x-hat (Eq. 8);
* :mod:`.denoiser` - the contract ``eps(x_t, t, cond)`` and the MLP denoiser;
* :mod:`.normalize` - designs and goals in the denoiser's units, gradients through them;
* :mod:`.sampling` - the probability-flow ODE / DDIM sampler (Eq. 7);
* :mod:`.guidance` - classifier-free (Eq. 10) and energy guidance (Eq. 9) as wrappers;
* :mod:`.particles` - particle sampling of the base distribution (Algorithm 1);
* :mod:`.train` - training on run datasets; :mod:`.prior` - prior files and sampling.

Energies come in from outside (the run loop of :mod:`diffdesign_ros.optim`).
"""
