"""The KL distillation term of the Dynamic Decoder (Eq. 17)."""
from __future__ import annotations

from torch import Tensor


def kl_distillation(student: Tensor, teacher: Tensor, temperature: float = 1.0) -> Tensor:
    """``KL(teacher || student)`` of softmax distributions over the feature dimension, mean over the rest.

    The teacher is the feature of the better-scored horizon and is detached, so only the student learns.

    Args:
        student: [..., D] hidden features.
        teacher: [..., D] hidden features of the same agents (and modes).
        temperature: softmax temperature tau (> 0).

    Returns:
        A scalar, 0 where teacher and student coincide (and for an empty input).
    """
    if student.shape != teacher.shape:
        raise ValueError(f"student and teacher: shapes differ ({tuple(student.shape)} vs {tuple(teacher.shape)})")
    if temperature <= 0:
        raise ValueError(f"temperature: must be positive, got {temperature}")
    if student.numel() == 0:
        return student.sum()
    log_p = (teacher.detach() / temperature).log_softmax(-1)
    log_q = (student / temperature).log_softmax(-1)
    return (log_p.exp() * (log_p - log_q)).sum(-1).mean()
