"""The networks: the DSLP U-Net and the world model. torch is imported here, in live/, weights/check and the learner."""
