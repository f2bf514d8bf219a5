"""Active participation: predicting the questionnaire score from the contact-force features.

A pure package (numpy only, no I/O): datasets from session records (``dataset``), the paper's
PSO-BP network (``psobp``), honest baselines (``baselines``), repeated cross-validation with
confidence intervals (``evaluate``) and parameter recommendations (``recommend``). Loading
records from the database and simulating cohorts live in the backend (``backend.cohort``,
``backend.participation_service``).
"""
