"""`aid train ppo`: PPO on IntentMAIPP's pointer policy."""
