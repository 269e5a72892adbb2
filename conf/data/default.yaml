# Shard streaming (datamodules/shards.py). Batches count monitored scenes (scene group x failure).
_target_: datamodules.SparqDataModule
dir: ${paths.data_dir}/synthetic   # a dataset written by generate.py (has manifest.json)
features: ${model.features}        # the model's input config: one definition for both
batch_size: 64                     # training samples per batch (per rank)
eval_batch_size: 64                # validation/test samples per batch
num_workers: 2                     # DataLoader worker processes (per rank)
prefetch_factor: 2                 # batches each worker keeps ready
pin_memory: false                  # true on GPU machines
train_batches_per_epoch: null      # batches per rank and epoch; null: one pass over train / (batch x ranks)
train_shards: null                 # train on the first N train shards of each set only (data-size studies); null: all
test_shards: null                  # test on the first N test shards of each set only; null: all
test_failures_per_scene: null      # test on the first K failures of each scene only (more scenes per second); null: all
extra_train: []                    # more datasets whose shards join training (val/test stay data.dir's), e.g. real
                                   # logs: [{dir: data/real_train, split: train, share: 0.3}]; split: which of its
                                   # splits (default train); share: that fraction of the training samples (null: in
                                   # proportion to its samples). Each must match data.dir's planner, labels,
                                   # report model and timing (docs/data.md, "Real logs mixed into training")
shuffle_buffer: 1000               # samples in each worker's shuffle buffer (K samples share one group)
resampled: true                    # training draws shards with replacement (needed for equal DDP epochs)
shardshuffle: 100                  # shard shuffle buffer when resampled is false (int, or false)
plans_per_sample: 64               # training keeps the candidate + 63 random plans; null: all plans
eval_plans_per_sample: null        # validation/test: every plan
trim: true                         # cut agent/polyline padding to the batch's largest valid count
seed: ${seed}
