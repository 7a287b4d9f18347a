import os

import gymnasium as gym

import cp3er_client  # noqa: F401  (registers the cp3er/... Gymnasium ids)

address = os.environ.get("CP3ER_ENV_ADDRESS", "127.0.0.1:50051")
env = gym.make("cp3er/dmc-cheetah_run-v0", address=address, image_size=64, action_repeat=8)
obs, info = env.reset(seed=0)  # obs: uint8 [3 * frame_stack, 64, 64], channels first
episode_return, done = 0.0, False
while not done:
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    episode_return += reward
    done = terminated or truncated
print(f"return {episode_return:.2f}, last obs {obs.shape} {obs.dtype}")
env.close()
