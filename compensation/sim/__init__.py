"""The simulated world, a room of its own: what the simulated cell truly is (its arm's geometry and
compliance, the bone and its cutting force, the sensors and their errors), its experiments and its
zenoh node. Only the dry run, ``ronaf sim``, the command line and the tests import it; the planner,
the estimators, the corrector and the service never read its truth (tests/test_repo.py holds it)."""
