# 3 logits (0 Safe, 1 Risky, 2 Critical), weighted cross-entropy.
name: classification
class_weights: [1.0, 1.0, 1.0]   # Safe, Risky, Critical
label_smoothing: 0.0
