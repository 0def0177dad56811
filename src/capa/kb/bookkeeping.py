"""The tables a capa database keeps beside its own schema: capa's version table, Alembic's
default one (capa's until 0009, Optuna's now), and Optuna's study storage (`capa tune`). Named in
a module of their own, which imports nothing, so that opening a database needs no alembic."""

VERSION_TABLE = "capa_version"
LEGACY_VERSION_TABLE = "alembic_version"
OPTUNA_TABLES = frozenset(
    {
        "studies",
        "study_directions",
        "study_user_attributes",
        "study_system_attributes",
        "trials",
        "trial_user_attributes",
        "trial_system_attributes",
        "trial_params",
        "trial_values",
        "trial_intermediate_values",
        "trial_heartbeats",
        "version_info",
        LEGACY_VERSION_TABLE,
    }
)
