from sb3_fasttd3.fastsac.fastsac import FastSAC
from sb3_fasttd3.fastsac.policies import FastSACPolicy, MlpPolicy, MultiInputPolicy

__all__ = ["FastSAC", "FastSACPolicy", "MlpPolicy", "MultiInputPolicy"]
