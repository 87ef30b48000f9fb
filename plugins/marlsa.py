""" MARLSA: speed advisories from a multi-agent RL policy (marl-sa), once per simulated second.

Every simulated second it extracts the state of every aircraft (the paper's relative polar features),
issues one -5/0/+5 kt CAS advisory per aircraft when a policy is loaded and advisories are on, removes
aircraft past their last waypoint, past their expected arrival + 20 min, or in NMAC, and accumulates the
metrics (NMACs, time in loss of separation, speed adherence). Type MARLSA for its subcommands.
Separation is 3-D: a loss of separation is within 5 NM and less than 1000 ft vertically, an NMAC within
500 ft and less than 100 ft vertically.
The logic lives in the marl_sa package (marl_sa.deploy.advisor); this file only adapts it to BlueSky.
"""
import bluesky as bs
import numpy as np
from bluesky import core, stack, traf
from bluesky.stack import simstack

from marl_sa.adapter import sim
from marl_sa.deploy.advisor import NO_ACTION, Host

instance = None


def init_plugin():
    ''' Plugin initialisation function. '''
    global instance
    instance = Marlsa()  # an Entity registers itself with BlueSky; the global lets tools reach it

    config = {
        'plugin_name': 'MARLSA',
        'plugin_type': 'sim',
    }
    return config


class Marlsa(core.Entity):
    ''' The MARLSA plugin: one policy host per simulation node. '''

    def __init__(self):
        super().__init__()
        sim.attach()  # the BlueSky marl_sa started, or the one this node runs (GUI, headless node)
        self.host = Host(echo=_echo)
        with self.settrafarrays():
            # The last advisory per aircraft, for other plugins and the GUI's variable explorer;
            # BlueSky keeps it aligned through creates and deletes.
            self.last_action = np.array([], dtype=int)

    def create(self, n=1):
        super().create(n)
        self.last_action[-n:] = NO_ACTION
        # Called inside CRE, before the first step flies them: the CAS they were created with.
        self.host.created(traf.id[-n:], traf.cas[-n:], traf.type[-n:])

    def reset(self):
        super().reset()
        self.host.reset()

    @core.timed_function(name='MARLSA', dt=1.0)
    def update(self, dt):
        ''' The advisory cycle, once per simulated second (dt: the interval BlueSky's timer achieved). '''
        issued = self.host.tick(dt_s=dt)
        if issued is not None:
            row = {cs: k for k, cs in enumerate(traf.id)}
            for cs, action in zip(*issued, strict=True):
                k = row.get(cs)
                if k is not None:
                    self.last_action[k] = action

    @stack.command(name='MARLSA')
    def marlsa(self, args: 'string' = ''):
        ''' MARLSA [POLICY path|none|mvp, ON, OFF, DESIRED acid kt, METRICS path.csv,
            LOG path.csv|OFF, STATUS, RANGE nm, REMOVE ON|OFF, RESET, HELP]
            Speed advisories from a trained multi-agent RL policy (marl-sa). '''
        ok, text = self.host.command(args)
        _print_if_networked(text)
        return ok, text


def _networked():
    # A node of the headless server or the GUI: its stack replies go to clients that may not exist.
    return not type(bs.net).__module__.endswith('detached')


def _print_if_networked(text):
    if text and _networked():
        print(text, flush=True)


def _echo(text):
    simstack.echo(text)
    _print_if_networked(text)
