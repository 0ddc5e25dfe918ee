"""mapreview.review"""
