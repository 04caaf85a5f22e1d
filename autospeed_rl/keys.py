"""TensorDict keys of AutoSpeed's entries.

Everything AutoSpeed adds lives under ``"autospeed"``: torchrl's ``VLAAction``
tensorclass (``"vla_action"``) has fixed fields, so the chunk itself stays at
torchrl's ``("vla_action", "chunk")`` and the rest goes here.
"""

from tensordict.utils import NestedKey

AUTOSPEED_KEY: NestedKey = "autospeed"
#: ``[*B, M, H, D]`` retimed supervision targets.
CANDIDATES_KEY: NestedKey = (AUTOSPEED_KEY, "candidates")
#: ``[*B, M, H]`` True where a candidate step lies past the demonstration's end.
CANDIDATES_IS_PAD_KEY: NestedKey = (AUTOSPEED_KEY, "candidates_is_pad")
#: ``[*B, M]`` the ratio of each candidate, in the candidates' order.
CANDIDATE_RATIOS_KEY: NestedKey = (AUTOSPEED_KEY, "candidate_ratios")
#: ``[*B, M]`` False where a candidate leaves the action bounds or the step limit.
FEASIBLE_KEY: NestedKey = (AUTOSPEED_KEY, "feasible")
#: ``[*B, M]`` the ratio head's logits over the ratio set.
RATIO_LOGITS_KEY: NestedKey = (AUTOSPEED_KEY, "ratio_logits")
#: ``[*B, 1]`` the speed ratio a policy asks for.
RATIO_KEY: NestedKey = (AUTOSPEED_KEY, "ratio")
#: ``[*B, 1]`` int64, the issue number of the chunk beside it: 0 (or absent) for a policy
#: that issues a new chunk every step; from 1 on for one that skips steps, so that a chunk
#: carried over into a later step is recognised as the same chunk.
CHUNK_ID_KEY: NestedKey = (AUTOSPEED_KEY, "chunk_id")
#: ``[*B, 1]`` NTA's progress clock (demonstration time) of the step about to be taken.
PROGRESS_KEY: NestedKey = (AUTOSPEED_KEY, "progress")
#: ``[*B, F]`` a chunk policy's latent features (what the ratio head reads).
FEATURES_KEY: NestedKey = "features"
#: ``[*B]`` or ``[*B, 1]`` integer task id of multi-task policies.
TASK_KEY: NestedKey = "task"
#: Camera frames, one entry per camera: ``(PIXELS_KEY, camera)`` uint8 ``[*B, 3, h, w]``,
#: as the simulators return them and the demonstrations store them.
PIXELS_KEY: NestedKey = "pixels"
