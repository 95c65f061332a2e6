import pytest

from explorevla_rl.training.config import small_cpu
from explorevla_rl.training.resume import check_resumable, stored_config


@pytest.mark.parametrize("change, match", [
    (dict(noise="per_pose", min_log_std=None), r"noise='kinematic', this run has noise='per_pose'"),
    (dict(bc_coef=0.0), r"written with bc_coef=3.0, this run has bc_coef=0.0"),
    (dict(noise_settings={"speed_std_mps": [0.5, 0.25]}), r"written with noise_settings=\{\}"),
    (dict(env="closed_loop"), r"written with env='scene_replay'"),
])
def test_a_checkpoint_of_other_exploration_or_anchor_settings_is_not_resumed(change, match):
    saved = stored_config(small_cpu())
    with pytest.raises(ValueError, match=match):
        check_resumable(small_cpu(**change), saved, "last.pt")


def test_settings_that_may_change_resume_and_new_fields_count_as_their_default():
    saved = stored_config(small_cpu(noise="per_pose", hold_coef=0.0, bc_coef=0.0))
    check_resumable(small_cpu(noise="per_pose", hold_coef=0.0, bc_coef=0.0, steps=500, logger="none"), saved,
                    "last.pt")
    del saved["hold_coef"]  # a checkpoint written before the field existed: it had the default (0)
    check_resumable(small_cpu(noise="per_pose", hold_coef=0.0, bc_coef=0.0), saved, "last.pt")
    with pytest.raises(ValueError, match=r"written with hold_coef=0.0, this run has hold_coef=1.0"):
        check_resumable(small_cpu(noise="per_pose", bc_coef=0.0), saved, "last.pt")
