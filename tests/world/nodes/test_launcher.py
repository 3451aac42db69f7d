"""The launcher's own words: what its startup line says about resolving the scenario."""

from __future__ import annotations

from world.nodes.launcher import preparation_note


def test_a_quick_preparation_goes_unmentioned():
    assert preparation_note(0.4, kmeans_s=0.0, done=50, restarts=50) == ""


def test_a_slow_preparation_from_the_cache_says_only_how_long():
    assert preparation_note(3.2, kmeans_s=0.0, done=50, restarts=50) == " (3.2 s of it resolving the scenario)"


def test_k_means_on_first_use_says_how_long_it_took_and_whether_the_budget_cut_it():
    whole = preparation_note(31.0, kmeans_s=28.4, done=50, restarts=50)
    assert whole == " (31.0 s of it resolving the scenario; weighted k-means on first use: 50 restarts in 28.4 s)"
    cut = preparation_note(63.5, kmeans_s=60.9, done=36, restarts=50)
    assert "36 of 50 restarts, cut by truth.kmeans_budget_s in 60.9 s" in cut
