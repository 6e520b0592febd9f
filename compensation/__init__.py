"""Calibration, identification, pre-compensation, online correction, streaming, the dry run and the
``ronaf`` command, in rooms: ``calibration``, ``precomp``, ``online``, ``service``, ``dryrun``, ``cli``."""
