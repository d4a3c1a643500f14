"""Tensordict key names used across mist-torchrl, defined once.

Paper symbol -> key (paper: ``../shared`` seed, Sections 2-3; TorchRL DreamerV3
naming where it already exists):

===================  ==============================  =====================================
paper                key                             meaning
===================  ==============================  =====================================
o_t (vector)         ``"observation"``               observation the agent encodes
o_t (pixels)         ``"pixels"``                    uint8 image, channels first
s^k_t (true)         ``"state_factors"``             ground-truth factors; never read by
                                                     the agent, only by probes
z_t                  ``"state"``                     RSSM stochastic latent (TorchRL)
h_t                  ``"belief"``                    RSSM deterministic latent (TorchRL)
e_t                  ``"encoded_latents"``           observation embedding (TorchRL)
a_t                  ``"action"``                    action
r_t                  ``"reward"``                    reward
episode start        ``"is_init"``                   set by ``InitTracker``
g (task descriptor)  ``"task"``                      encoded task instruction
success              ``"success"``                   task solved (suites that define it)
subtask success      ``"subtask_success"``           per subtask of a sequence (Franka Kitchen)
simulator failure    ``"sim_error"``                 the step ended because the simulator raised
===================  ==============================  =====================================
"""

OBSERVATION = "observation"
PIXELS = "pixels"
STATE_FACTORS = "state_factors"
STATE = "state"
BELIEF = "belief"
ENCODED = "encoded_latents"
ACTION = "action"
REWARD = "reward"
IS_INIT = "is_init"
INTERVENTION = "intervention"
TASK = "task"
SUCCESS = "success"
SUBTASK_SUCCESS = "subtask_success"
SIM_ERROR = "sim_error"
