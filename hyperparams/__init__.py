"""RL-Zoo hyperparameter files shipped with staq_sb3 (installed as ``staq_sb3.hyperparams``)."""
