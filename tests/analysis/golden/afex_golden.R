# Golden values for tests/analysis/test_stats_golden.py, from R (Debian r-cran-afex).
# Not run by the test suite: run by hand and paste the printed numbers as literals.
#   Rscript tests/analysis/golden/afex_golden.R   (from the repository root)
# Versions used: R 4.2, afex 1.2.1, emmeans 1.8.4.1, lme4 1.1.31, car 3.1.1.
suppressPackageStartupMessages({
  library(afex)
  library(emmeans)
  library(lme4)
  library(car)
})
options(digits = 15)
d <- read.csv("tests/analysis/golden/rm_duration.csv")
d$participant <- factor(d$participant)
d$method <- factor(d$method, levels = c("DC", "NG", "LB", "OA"))

cat("== aov_ez, uncorrected, ges\n")
fit <- aov_ez(id = "participant", dv = "duration_s", data = d, within = "method",
              anova_table = list(correction = "none", es = "ges"))
print(as.data.frame(fit$anova_table), digits = 15)
cat("== aov_ez, Greenhouse-Geisser, pes\n")
print(as.data.frame(anova(fit, correction = "GG", es = "pes")), digits = 15)
cat("== Mauchly and GG epsilon\n")
s <- summary(fit)
print(unclass(s$sphericity.tests), digits = 15)
print(unclass(s$pval.adjustments), digits = 15)

cat("== emmeans pairs, Holm (multivariate model = paired t-tests)\n")
ph <- summary(pairs(emmeans(fit, ~method), adjust = "holm"))
print(data.frame(contrast = as.character(ph$contrast), estimate = ph$estimate, df = ph$df,
                 t = ph$t.ratio, p_holm = ph$p.value), digits = 15)

cat("== friedman.test\n")
ft <- friedman.test(duration_s ~ method | participant, data = d)
print(c(statistic = unname(ft$statistic), df = unname(ft$parameter), p = ft$p.value), digits = 15)

cat("== missing cell (P03 x NG removed): lmer REML + car::Anova Wald chisq\n")
dm <- d[!(d$participant == "P03" & d$method == "NG"), ]
m <- lmer(duration_s ~ method + (1 | participant), data = dm, REML = TRUE)
print(as.data.frame(car::Anova(m)), digits = 15)
print(fixef(m), digits = 15)
