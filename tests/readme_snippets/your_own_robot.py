from toolbox import compute_metrics, examples_dir, resolve_model, simulate

robots = examples_dir() / "robots"  # the shipped examples, found from any directory
robot = resolve_model(robots / "tool_point.py")  # or a RobotModel; your own file: "my/robot.py:robot", from the current directory
res = simulate(scenario=robots / "tool_point_route.toml", controller="nn",
               plant_model=robot, controller_model=robot, plant="full")
print(res.success, compute_metrics(res)["iae_position"])
