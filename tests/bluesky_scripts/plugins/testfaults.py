"""A BlueSky plugin for tests: CRASH kills the process, HANG never returns.

tests/test_evaluate.py copies it into a BlueSky workdir's plugins folder, where BlueSky finds its plugins."""

import os
import time

from bluesky import stack


def init_plugin():
    return {'plugin_name': 'TESTFAULTS', 'plugin_type': 'sim'}


@stack.command(name='CRASH')
def crash():
    os._exit(3)


@stack.command(name='HANG')
def hang():
    while True:
        time.sleep(1)
