"""The BUOL paper's 3D-Front ablation numbers (Tables 4-5 and the appendix per-class table)."""

from __future__ import annotations

# Rows of the ablation study, keyed like the sweep's rows.
ROWS = {
    "td_pd_random": {"label": "TD-PD", "lifted": "Instance", "assignment": "random"},
    "td_pd_category": {"label": "TD-PD (category)", "lifted": "Instance", "assignment": "category"},
    "bu_3d": {"label": "BU-3D", "lifted": "Semantics", "assignment": "category"},
    "bu": {"label": "BU", "lifted": "Semantics", "assignment": "category"},
    "buol": {"label": "BUOL", "lifted": "Semantics", "assignment": "category"},
    # The semantic prior's A/B on ground-truth 2D (ablations/conf/sweep/prior.yaml; not in paper)
    "bu_gt2d": {"label": "BU, GT 2D, prior", "lifted": "Semantics", "assignment": "category"},
    "bu_gt2d_noprior": {"label": "BU, GT 2D, no prior", "lifted": "Semantics",
                        "assignment": "category"},
    "buol_gt2d": {"label": "BUOL, GT 2D, prior", "lifted": "Semantics", "assignment": "category"},
    "buol_gt2d_noprior": {"label": "BUOL, GT 2D, no prior", "lifted": "Semantics",
                          "assignment": "category"},
    # Trained 2D semantics and centers, ground-truth depth and multi-plane occupancy
    # (ablations/conf/sweep/geometry.yaml; not in the paper): what the 2D depth error costs.
    "bu_gtgeom": {"label": "BU, GT geometry", "lifted": "Semantics", "assignment": "category"},
    "buol_gtgeom": {"label": "BUOL, GT geometry", "lifted": "Semantics",
                    "assignment": "category"},
    "bu_3d_gtgeom": {"label": "BU-3D, GT geometry", "lifted": "Semantics",
                     "assignment": "category"},
    # The paper's x10 depth terms in the 2D loss (ablations/conf/sweep/depth.yaml; a probe).
    "bu_depth10": {"label": "BU, x10 depth", "lifted": "Semantics", "assignment": "category"},
    "buol_depth10": {"label": "BUOL, x10 depth", "lifted": "Semantics", "assignment": "category"},
    # The trained depth with a share of its error (ablations/conf/sweep/depth_error.yaml;
    # not in the paper): how good the depth has to be.
    **{f"{v}_err{e}": {"label": f"{label}, {e} % of the depth error", "lifted": "Semantics",
                       "assignment": "category"}
       for e in (80, 50, 0) for v, label in (("bu", "BU"), ("buol", "BUOL"))},
}
PRIOR_ROWS = ("bu_gt2d", "bu_gt2d_noprior", "buol_gt2d", "buol_gt2d_noprior")
GEOMETRY_ROWS = ("bu_3d", "bu", "buol", "bu_3d_gtgeom", "bu_gtgeom", "buol_gtgeom")
DEPTH_ROWS = ("bu", "buol", "bu_depth10", "buol_depth10")
DEPTH_ERROR_ROWS = ("bu", "buol", "bu_err80", "buol_err80", "bu_err50", "buol_err50", "bu_err0",
                    "buol_err0")
VARIANT_ROWS = ("td_pd_random", "bu_3d", "bu", "buol")  # Table 4
ASSIGNMENT_ROWS = ("td_pd_random", "td_pd_category", "bu")  # Table 5

SUMMARY = {  # PRQ, RSQ, RRQ, PRQ_th, PRQ_st
    "td_pd_random": {"prq": 47.46, "rsq": 60.48, "rrq": 76.09, "prq_th": 42.25, "prq_st": 70.94},
    "td_pd_category": {"prq": 48.92, "rsq": 61.20, "rrq": 77.48},
    "bu_3d": {"prq": 46.73, "rsq": 59.17, "rrq": 76.68, "prq_th": 41.77, "prq_st": 69.07},
    "bu": {"prq": 50.76, "rsq": 60.66, "rrq": 81.94, "prq_th": 46.80, "prq_st": 68.55},
    "buol": {"prq": 54.01, "rsq": 63.81, "rrq": 82.99, "prq_th": 49.73, "prq_st": 73.30},
}

_CATEGORIES = (
    "cabinet",
    "bed",
    "chair",
    "sofa",
    "table",
    "desk",
    "dresser",
    "lamp",
    "other_furniture",
    "wall",
    "floor",
)
PER_CATEGORY = {  # appendix table, PRQ per category (BU-3D and TD-PD-category not published)
    "td_pd_random": dict(
        zip(
            _CATEGORIES,
            (47.67, 59.00, 36.59, 51.96, 42.72, 38.70, 47.18, 12.47, 43.93, 62.22, 79.66),
        )
    ),
    "bu": dict(
        zip(
            _CATEGORIES,
            (54.81, 55.77, 43.10, 54.81, 50.60, 49.02, 49.23, 14.74, 49.15, 62.73, 74.37),
        )
    ),
    "buol": dict(
        zip(
            _CATEGORIES,
            (56.06, 64.13, 46.46, 56.61, 52.72, 52.08, 50.97, 17.44, 51.08, 64.63, 81.97),
        )
    ),
}
CATEGORIES = _CATEGORIES

# Orderings the paper claims: (better row, worse row, what it shows).
ORDERINGS = (
    ("buol", "bu", "occupancy-aware lifting helps (BUOL > BU)"),
    ("bu", "td_pd_random", "bottom-up beats top-down (BU > TD-PD)"),
    ("buol", "td_pd_random", "BUOL beats the top-down baseline (BUOL > TD-PD)"),
    ("bu", "bu_3d", "2D centers group better than 3D centers (BU > BU-3D)"),
    ("bu", "td_pd_category", "semantic lifting beats category-sorted instance channels"),
    ("td_pd_category", "td_pd_random", "category-sorted beats random instance channels"),
)
# Paired comparisons of the prior A/B (ground-truth 2D).
PRIOR_ORDERINGS = (
    ("buol_gt2d", "bu_gt2d", "BUOL > BU on GT 2D, with the prior"),
    ("buol_gt2d_noprior", "bu_gt2d_noprior", "BUOL > BU on GT 2D, without the prior"),
    ("bu_gt2d", "bu_gt2d_noprior", "the prior helps BU (GT 2D)"),
    ("buol_gt2d", "buol_gt2d_noprior", "the prior helps BUOL (GT 2D)"),
)
# Paired comparisons of the geometry diagnostic (trained 2D vs GT depth and occupancy).
GEOMETRY_ORDERINGS = (
    ("buol_gtgeom", "bu_gtgeom", "BUOL > BU with ground-truth geometry"),
    ("bu_gtgeom", "bu_3d_gtgeom", "BU > BU-3D with ground-truth geometry"),
    ("bu_gtgeom", "bu", "ground-truth geometry helps BU"),
    ("buol_gtgeom", "buol", "ground-truth geometry helps BUOL"),
)
# Paired comparisons of the depth lever (2D x10 depth terms vs the CPU default's 1).
DEPTH_ORDERINGS = (
    ("buol_depth10", "bu_depth10", "BUOL > BU with the x10 depth terms"),
    ("bu_depth10", "bu", "the x10 depth terms help BU"),
    ("buol_depth10", "buol", "the x10 depth terms help BUOL"),
)
# Paired comparisons of the depth-error rows.
DEPTH_ERROR_ORDERINGS = (
    *((f"buol_err{e}", f"bu_err{e}", f"BUOL > BU at {e} % of the depth error")
      for e in (80, 50, 0)),
    ("bu_err80", "bu", "80 % of the depth error helps BU"),
    ("buol_err80", "buol", "80 % of the depth error helps BUOL"),
)
# Sections of the report beside the paper's tables: (title, rows, comparisons); one is shown
# when a run of one of its own rows (those not in the paper) is there.
DIAGNOSTICS = (
    ("The semantic prior on ground-truth 2D (not in the paper)", PRIOR_ROWS, PRIOR_ORDERINGS),
    ("Trained 2D semantics on ground-truth geometry (not in the paper)", GEOMETRY_ROWS,
     GEOMETRY_ORDERINGS),
    ("The paper's x10 depth terms in the 2D loss (a probe, not in the paper)", DEPTH_ROWS,
     DEPTH_ORDERINGS),
    ("The trained depth with a share of its error (not in the paper)", DEPTH_ERROR_ROWS,
     DEPTH_ERROR_ORDERINGS),
)
