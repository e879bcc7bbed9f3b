"""Training: the official recipe (optimizer, schedule, a pure ``train_step``) data-parallel
over a mesh with a workdir that resumes exactly (:mod:`~selective_jax.training.trainer`),
the official sequence loss (:mod:`~selective_jax.training.loss`), and the CPU step's host
allocator (:mod:`~selective_jax.training.host_memory`)."""
