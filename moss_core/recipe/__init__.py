"""Recipes and the two-stage runner.  ``train`` mirrors ``moss train``:

    from moss_core.recipe import train
    run_dir = train("sim_gr00t_small", data="data/sort", out="runs/sort", overrides=["stage2.steps=500"])
"""

from moss_core.recipe.schema import Recipe, RecipeError, load_recipe, recipe_names


def train(recipe, data, out, overrides=None, **kwargs):
    """-> run dir; see ``moss_core.recipe.runner.train`` for resume / max_steps / progress."""
    from moss_core.recipe.runner import train as _train

    return _train(recipe, data, out, overrides, **kwargs)


__all__ = ["Recipe", "RecipeError", "load_recipe", "recipe_names", "train"]
