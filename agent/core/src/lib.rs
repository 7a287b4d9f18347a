//! CP3ER (NeurIPS 2024): a consistency policy for visual RL, regularized by prioritized
//! proximal experience. One module per concept of the paper.
