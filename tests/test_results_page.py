"""The documentation's results page is what benchmarks/results/ gives (regenerated, not typed)."""

from benchmarks.results_page import PAGE, main, render


def test_results_page_is_regenerated_from_the_results():
    assert PAGE.read_text() == render(), "run python -m benchmarks.results_page"
    assert main(["--check"]) == 0


def test_every_benchmark_of_the_page_names_its_command():
    text = render()
    for bench in ("detection", "api_load", "latency", "filter_bank", "throughput", "scaling"):
        assert f"python -m benchmarks.{bench}`" in text
