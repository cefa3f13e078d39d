//! The policy gateway: robot observations in, executable actions out, in front of a vla-mesh router.
