# preset cpu: sections world, lm, brain, policy, train
