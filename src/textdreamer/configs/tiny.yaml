# preset tiny: sections world, lm, brain, policy, train
