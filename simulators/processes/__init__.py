"""Bus processes: ``fmguard plant``, ``attack``, ``operator`` and the one-command ``demo``.

Each is a standalone process with the common Zenoh flags (:mod:`fmguard.zenoh_flags`), a
``main(conf, ...)`` with plain typed arguments, ``configure_parser``/``run`` for the CLI, and a
clean exit (sessions closed, status 0) on SIGINT/SIGTERM. Keys: :mod:`.common`.
"""
