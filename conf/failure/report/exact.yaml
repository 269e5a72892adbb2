# The report is the missed agent's true state: the paper's data, and a test oracle (with predicted
# label futures the rule check on the report reproduces every label).
defaults:
  - noisy
  - _self_
model: exact
miss_prob: 0.0
false_report_prob: 0.0
