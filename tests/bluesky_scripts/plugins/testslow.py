"""A BlueSky plugin for tests: SLOW makes every simulated second take 0.2 s of wall time.

tests/test_evaluate.py copies it into a BlueSky workdir's plugins folder, where BlueSky finds its plugins."""

import time

from bluesky import core, stack

slow = [False]


def init_plugin():
    return {'plugin_name': 'TESTSLOW', 'plugin_type': 'sim'}


@core.timed_function(name='TESTSLOW', dt=1.0)
def update():
    if slow[0]:
        time.sleep(0.2)


@stack.command(name='SLOW')
def slow_on():
    slow[0] = True
