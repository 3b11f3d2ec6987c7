"""Plants the project has never tuned for (issue 41): run as a user would, with
``kkl-casadi run benchmarks.plants.unseen:NAME --preset quick`` and no options, on the
seeds :data:`benchmarks.plants.unseen.SEEDS` fixed before any of them was run."""
