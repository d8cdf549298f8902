# preset paper: sections world, lm, brain, policy, train
