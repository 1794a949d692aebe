"""Prompt text: how the parts of the paper's input sequence are written (Sec. 3.3, "VLM Backbone").

Model code never hard-codes these strings; the wording comes from ``PromptConfig`` so that a user (or a
pretrained checkpoint's chat format) can change it without touching the network.

The sequence for one step is
``[PAST] <image> [NOW] <image> Goal: <goal text with interleaved images> <HumanTip> tip </HumanTip> <proprio>
Reflect: <reflection> [ACT] x K``.
"""

from __future__ import annotations

# Special tokens added to every tokenizer (paper's names, plus placeholders for image and proprio slots).
PAST = "[PAST]"
NOW = "[NOW]"
ACT = "[ACT]"
TIP_START = "<HumanTip>"
TIP_END = "</HumanTip>"
IMG_START = "<img>"
IMG_END = "</img>"
IMG_CONTEXT = "<IMG_CONTEXT>"  # InternVL's own image placeholder token
PROPRIO = "<proprio>"
GOAL_IMAGE_MARK = "<image>"  # where a goal image sits inside the goal text (Interleave-VLA style)
MAX_READER_GOAL_TOKENS = 64  # the goal reader's text (reader_goal) is cut to this many tokens

SPECIAL_TOKENS: tuple[str, ...] = (
    PAST,
    NOW,
    ACT,
    TIP_START,
    TIP_END,
    IMG_START,
    IMG_END,
    IMG_CONTEXT,
    PROPRIO,
)


def reader_goal(goal_text: str, human_tip: str | None = None, reflection: str | None = None) -> str:
    """What the action expert's goal reader reads (``ActionExpertConfig.goal_reader``): the goal text without its
    image marks, then the human's tips so far, in one line ("put the carrot on the plate the red carrot"); with
    ``reflection`` (``ActionExpertConfig.goal_reader_reflection``) the step's reflection first, so that the cut to
    ``MAX_READER_GOAL_TOKENS`` never takes it ("Step 1 of 2: reach the red spoon. put the red spoon, then ...")."""
    parts = [reflection, goal_text.replace(GOAL_IMAGE_MARK, " "), human_tip]
    return " ".join(" ".join(p.split()) for p in parts if p and p.strip())
