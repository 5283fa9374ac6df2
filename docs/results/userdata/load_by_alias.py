# Load the registered controller by its alias in a fresh process and play CartPole-v1 with it.
import mlflow, numpy as np, gymnasium as gym
mlflow.set_tracking_uri("sqlite:///mlflow.db")
policy = mlflow.pyfunc.load_model("models:/qmax-userdata-controller@selected")
env = gym.make("CartPole-v1")
lengths = []
for ep in range(20):
    obs, _ = env.reset(seed=1000 + ep); n = 0; done = False
    while not done:
        a = int(policy.predict(np.asarray(obs, np.float32)[None])[0])
        obs, _, te, tr, _ = env.step(a); n += 1; done = te or tr
    lengths.append(n)
print("alias 'selected' in a fresh process, 20 episodes:", lengths)
