EX=$(python -c "import toolbox; print(toolbox.examples_dir())")   # the shipped examples, from any directory
python -m derivation --model $EX/robots/pioneer.py:robot --out my-derivation
python -m toolbox scenarios --template line --model $EX/robots/pioneer.py:robot > my.toml   # [params] = the model's
python -m toolbox simulate  --scenario my.toml --controller nn --model $EX/robots/pioneer.py:robot
python -m toolbox simulate  ... --plant-model robots/b.py:robot --controller-model robots/a.py:robot
python -m toolbox verify    --model $EX/robots/pioneer.py:robot --scenario my.toml
python -m toolbox linearize --model $EX/robots/pioneer.py:robot --scenario my.toml
python -m toolbox codegen   --controller nn --model $EX/robots/pioneer.py:robot --out c/
python -m toolbox study     --scenario my.toml --model $EX/robots/pioneer.py:robot --quick --out my-study
