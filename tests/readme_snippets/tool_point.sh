python -m toolbox bench     --model $EX/robots/tool_point.py:robot --scenario $EX/robots/tool_point_route.toml
python -m toolbox fmu       --model $EX/robots/tool_point.py:robot --scenario $EX/robots/tool_point_route.toml --controller nn --out fmus
python -m toolbox linearize --model $EX/robots/tool_point.py:robot --scenario $EX/robots/tool_point_route.toml --gains-study --out control
python -m toolbox campaign  my-campaign.toml --model $EX/robots/tool_point.py:robot --out my-campaign
