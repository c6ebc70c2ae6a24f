"""One file per algorithm (dqn, a2c, ppo, sac, rnd_ppo); each H-variant is its base file with the HP/HR hooks on."""
