"""How the robot is observed: the one source of the observation settings (docs/design.md, "Observation").

Collection (`pipeline.tasks.base.EnvConfig`, `dimwam collect`'s options), the model's data contract
(`dimwam.config.DataConfig`), the backbone's local window (`BackboneConfig.window`) and the tasks' evidence gaps
(`pipeline.tasks.base.min_gap_steps`) take their defaults from here; the backbone's camera count and latent shape
are derived from a preset's data and encoder configs (`dimwam.config.Preset`). No torch: the simulator workers
import it.
"""

CAMERAS = ("head", "front")  # no wrist view: it leaks the answer (paper Table I)
IMAGE_SIZE = 64  # px, square; 64 px suffices for the motions (docs/design.md, "Scale")
FRAME_STRIDE = 4  # control steps per rendered frame: one latent frame per 4 actions (LingBot-VA's J = 4)
WINDOW = 30  # frames of the model's local context (paper: 30); the tasks' evidence gaps are built around it
# input-frame subsampling per task-memory category (paper Sec. IV: M(1) tasks at stride 1, M(n) tasks at 2)
TMC_STRIDE = {"M(1)": 1, "M(n)": 2}
