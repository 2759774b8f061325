from toolbox import compute_metrics, simulate

res = simulate(scenario="ellipse", controller="nn", robust="tanh", epsilon=0.05,
               plant_model="com", controller_model="paper", overrides={"params.d": 0.1})
print(res.success, compute_metrics(res)["iae_position"])
