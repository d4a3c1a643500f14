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
[o_t, z]             ``"skill_input"``               what a skill policy and its Q-functions read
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

# --------------------------------------------------------------------------- MIST structure and policies
MASKED_STATE = "mist_state"
"""The masked stochastic latent ``m * z`` (what the actor and value read)."""
MASKED_BELIEF = "mist_belief"
"""The masked deterministic latent ``m * h``."""
MASK_GATE = "mask_gate"
"""The gate ``m`` of each coordinate."""
MIST_OBS = "mist_obs"
"""A policy recipe's MIST state (or whole latent) of a frozen world model, written by ``MistStateTransform``."""
POLICY_OBS = "policy_obs"
"""The (normalised) input of a policy recipe's actor and critics."""
FIRST_POSTERIOR_LOGITS = "first_posterior_logits"
"""The posterior logits of an episode's first observation (the world model's first step)."""

# --------------------------------------------------------------------------- replay
TRAJ_KEY = ("collector", "traj_ids")
"""The collector's trajectory id of each step; replayed sequences never cross two."""
FRAME_INDEX, FRAME_ENV = "frame_index", "frame_env"
"""Per stored step (``SharedFrames``): where its observation frame is, and in which env's frames."""

# --------------------------------------------------------------------------- exploration
SKILL = "skill"
"""z: the skill the exploration policy is conditioned on, ``[*batch, d_z]``, unit norm."""
SKILL_STEPS = ("skill_state", "steps")
"""Steps since the current skill was drawn, ``[*batch, 1]`` (int64); per env, reset with it."""
INTRINSIC_REWARD = "intrinsic_reward"
"""r_int: a skill reward (DIAYN's log q(z|s') - log p(z), METRA's (phi(s') - phi(s))^T z), under ``"next"``."""
SEGMENTS = "segments"
"""The k-step observation segments of an intervention rollout set."""
SEPARABILITY_REWARD = "separability_reward"
"""The per-step separability reward under ``"next"``."""
WM_LATENT = "wm_latent"
"""``[posterior class probabilities of s, belief h]`` of an explorer's world model after each observation."""
WM_STATE = "wm_state"
"""An explorer's world model's carried recurrent state: ``("wm_state", "state")`` and ``("wm_state", "belief")``."""

SKILL_INPUT = "skill_input"
"""What an explorer's networks read: the observation, or its world model's latent."""
