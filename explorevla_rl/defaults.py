"""The paper's defaults, in one place. Library signatures and config dataclasses read them from here.

Sources are the ExploreVLA paper's text (see docs/paper_index.md).

Example:
    >>> from explorevla_rl import defaults
    >>> defaults.GROUP_SIZE, defaults.KL_COEF, defaults.CLIP_EPSILON
    (8, 0.01, 0.1)
"""

GROUP_SIZE = 8  # "the group size is set to G=8"
KL_COEF = 0.01  # "KL penalty coefficient beta = 0.01"
CLIP_EPSILON = 0.1  # "clipping range epsilon = 0.1"
SAFETY_DELTA = 0.9  # "The safety threshold delta ... is set to 0.9"
BONUS_WEIGHT = 0.5  # "the exploration bonus weight lambda is set to 0.5"
LORA_RANK = 32  # "LoRA with rank 32"
LORA_ALPHA = 64  # not stated in the paper; the common 2 x rank
LORA_DROPOUT = 0.0  # 0 so that the first GRPO ratio is exactly 1
STAGE2_LR = 3e-6  # "learning rate of 3e-6" (AdamW)
STAGE1_LR = 3e-5  # "the learning rate is 3e-5" (AdamW)
NUM_PAST_FRAMES = 1  # current + 1 past frame (0.5 s earlier)
NUM_FUTURE_FRAMES = 1  # predict 1 future frame 0.5 s ahead
CODEBOOK_SIZE_REAL = 8192  # "codebook of size K=8,192"
IMAGE_HW_REAL = (256, 448)  # real-scale image size; 16 x 16 patches
IMAGE_HW_SMALL = (64, 112)  # CPU-scale synthetic images (same aspect ratio)
BEST_OF_N = 6  # best-of-N evaluation (table note)
