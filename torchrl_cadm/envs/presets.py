"""Parameter sets of the paper's tasks (train / moderate / extreme), as package data.

Each regime is a list of *corners*; at every reset a corner is drawn uniformly, then each
parameter uniformly from that corner's set of values. Values are multipliers of the nominal
MuJoCo model value for the MuJoCo tasks and absolute values for CartPole and Pendulum.
``tests/test_presets.py`` checks :data:`TASK_PRESETS` against ``shared/reference/cadm2020.json``.
:data:`DMC_PRESETS` holds the dm_control tasks' sets, which no paper gives (they are HalfCheetah's).
"""

from __future__ import annotations

REGIMES = ("train", "moderate", "extreme")

TASK_PRESETS: dict[str, dict] = {'cartpole': {'episode_length': 200,
              'regimes': {'train': [{'force': [5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15],
                                     'length': [0.4, 0.45, 0.5, 0.55, 0.6]}],
                          'moderate': [{'force': [3.0, 3.5], 'length': [0.25, 0.3]},
                                       {'force': [16.5, 17.0], 'length': [0.7, 0.75]}],
                          'extreme': [{'force': [2.0, 2.5], 'length': [0.15, 0.2]},
                                      {'force': [17.5, 18.0], 'length': [0.8, 0.85]}]}},
 'pendulum': {'episode_length': 200,
              'regimes': {'train': [{'mass': [0.75, 0.8, 0.85, 0.9, 0.95, 1.0, 1.05, 1.1, 1.15, 1.2, 1.25],
                                     'length': [0.75,
                                                0.8,
                                                0.85,
                                                0.9,
                                                0.95,
                                                1.0,
                                                1.05,
                                                1.1,
                                                1.15,
                                                1.2,
                                                1.25]}],
                          'moderate': [{'mass': [0.5, 0.7], 'length': [1.3, 1.5]},
                                       {'mass': [1.3, 1.5], 'length': [0.5, 0.7]}],
                          'extreme': [{'mass': [0.2, 0.4], 'length': [1.6, 1.8]},
                                      {'mass': [1.6, 1.8], 'length': [0.2, 0.4]}]}},
 'halfcheetah': {'episode_length': 1000,
                 'regimes': {'train': [{'mass': [0.75, 0.85, 1.0, 1.15, 1.25],
                                        'damping': [0.75, 0.85, 1.0, 1.15, 1.25]}],
                             'moderate': [{'mass': [0.4, 0.5], 'damping': [0.4, 0.5]},
                                          {'mass': [1.5, 1.6], 'damping': [1.5, 1.6]}],
                             'extreme': [{'mass': [0.2, 0.3], 'damping': [0.2, 0.3]},
                                         {'mass': [1.7, 1.8], 'damping': [1.7, 1.8]}]}},
 'crippled_halfcheetah': {'episode_length': 1000,
                          'regimes': {'train': [{'crippled': [[0], [1], [2], [3]]}],
                                      'moderate': [{'crippled': [[4], [5]]}],
                                      'extreme': [{'crippled': [[4, 5]]}]}},
 'ant': {'episode_length': 1000,
         'regimes': {'train': [{'mass': [0.85, 0.9, 0.95, 1.0]}],
                     'moderate': [{'mass': [0.2, 0.25, 0.3, 0.35, 0.4]}],
                     'extreme': [{'mass': [0.4, 0.45, 0.5, 0.55, 0.6]}]}},
 'slim_humanoid': {'episode_length': 1000,
                   'regimes': {'train': [{'mass': [0.8, 0.9, 1.0, 1.15, 1.25],
                                          'damping': [0.8, 0.9, 1.0, 1.15, 1.25]}],
                               'moderate': [{'mass': [0.6, 0.7], 'damping': [0.6, 0.7]},
                                            {'mass': [1.5, 1.6], 'damping': [1.5, 1.6]}],
                               'extreme': [{'mass': [0.4, 0.5], 'damping': [0.4, 0.5]},
                                           {'mass': [1.7, 1.8], 'damping': [1.7, 1.8]}]}}}

_MASS_DAMPING_REGIMES = {
    "train": [{"mass": [0.75, 0.85, 1.0, 1.15, 1.25], "damping": [0.75, 0.85, 1.0, 1.15, 1.25]}],
    "moderate": [{"mass": [0.4, 0.5], "damping": [0.4, 0.5]}, {"mass": [1.5, 1.6], "damping": [1.5, 1.6]}],
    "extreme": [{"mass": [0.2, 0.3], "damping": [0.2, 0.3]}, {"mass": [1.7, 1.8], "damping": [1.7, 1.8]}],
}

DMC_PRESETS: dict[str, dict] = {
    "dmc_cheetah_run": {"episode_length": 1000, "regimes": _MASS_DAMPING_REGIMES},
    "dmc_walker_walk": {"episode_length": 1000, "regimes": _MASS_DAMPING_REGIMES},
}
"""Parameter sets of the dm_control tasks (multipliers of the nominal model), as package data."""
